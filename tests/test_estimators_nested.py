"""Nested CV of the whole training procedure: no fold's procedure sees the patients it scores."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import auscultate.estimators.nested as nested
from auscultate.estimators.card import write_model_card
from auscultate.estimators.corpus import dataset_folds
from auscultate.estimators.spec import NestedSpec
from tests.test_estimators_train import _labeled_folder


def nested_stub(rep: dict[str, Any], structure: str, generations: int, **fields: Any) -> dict[str, Any]:
    """A nested report made with ``rep``'s settings: one outer fold assignment (seed 1) whose first fold
    chose ExtraTrees after ``generations`` generations, plus ``fields``."""
    fold = {"fold": 0, "chosen": ["ExtraTreesRegressor"], "tpot_generations_reached": generations}
    return {
        **{k: rep.get(k) for k in nested.SETTINGS},
        "outer_folds": 5,
        "fold_seed": 1,
        "command": f"python -m auscultate.estimators.nested --structure {structure}",
        "folds": [fold],
        **fields,
    }


def _tiny(tmp_path: Path, **kw: Any) -> dict[str, Any]:
    (tmp_path / "lab").mkdir(exist_ok=True)
    args: dict[str, Any] = dict(
        outer_folds=3,
        generations=1,
        population=4,
        cv=2,
        max_time_mins=0.5,
        seed=0,
        n_degrade=6,
        n_sim=12,
        labeled=_labeled_folder(tmp_path / "lab"),
        selection="inner-cv",
        window_seconds=0.0,
    )
    args.update(kw)
    return nested.nested_cv(NestedSpec("heart", no_data=True, **args), progress=False)


def test_each_fold_trains_without_the_patients_it_scores(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Record what every outer fold's procedure trains on: never a row of a patient that fold scores,
    and every scored sample is scored once, by the fold holding its patient."""
    seen: list[set[str]] = []
    corpus: list[Any] = []
    real_fit = nested.fit_procedure

    def spy(samples: Any, X: Any, flagged: Any, train_patients: np.ndarray, **kw: Any) -> Any:
        corpus[:] = list(samples)
        seen.append({s.group for s, t in zip(samples, train_patients, strict=True) if t})
        return real_fit(samples, X, flagged, train_patients, **kw)

    monkeypatch.setattr(nested, "fit_procedure", spy)
    rep = _tiny(tmp_path)
    assert len(seen) == len(rep["folds"]) == 3
    scored: list[str] = []
    for train_groups, fold in zip(seen, rep["folds"], strict=True):
        assert train_groups and not train_groups & set(fold["test_groups"]), (
            "a fold trained on a patient it scores"
        )
        scored += fold["test_groups"]
    assert len(scored) == len(set(scored)), "a patient was scored by two folds"
    assert set(scored) == {s.group for s in corpus}, "a patient was never scored"
    assert rep["pooled"]["n"] == len(corpus), "the pooled figures must cover every sample"
    assert rep["fold_seed"] == 1 and rep["budget"]["generations"] == 1
    assert 0.0 <= rep["pooled"]["mae_sim"] <= 1.0
    assert rep["repeated"]["n"] == 1 and rep["assignments"][0]["pooled"] == rep["pooled"]
    assert all(f["candidates"] and f["candidates"][0]["inner_mae"] > 0 for f in rep["folds"])
    assert len(rep["candidates_pooled"]) == len(rep["folds"][0]["candidates"])


def test_outer_folds_are_the_reports_first_cv_assignment() -> None:
    groups = [f"sim_{i}" for i in range(20)] + [f"pascal_b{i}" for i in range(10)]
    a = dataset_folds(groups, 5, 0 + 1)
    assert set(a.tolist()) == set(range(5))
    # patients never straddle folds
    for g in set(groups):
        assert len({int(f) for f, h in zip(a, groups, strict=True) if h == g}) == 1


def test_bad_arguments_are_one_line_errors(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="at least 2 outer folds"):
        nested.nested_cv(NestedSpec("heart", no_data=True, outer_folds=1))
    with pytest.raises(ValueError, match="first assignment >= 0"):
        nested.nested_cv(NestedSpec("heart", no_data=True, first_assignment=-1))
    with pytest.raises(ValueError, match="does not exist"):
        nested.nested_cv(NestedSpec("heart", data=tmp_path / "nope"))
    assert (
        nested.main(["--structure", "heart", "--no-data", "--outer-folds", "1", "--out", str(tmp_path)]) == 2
    )


def test_card_shows_nested_figures_only_for_matching_settings(tmp_path: Path) -> None:
    """The card puts the nested pooled figures beside the report's when the settings match, and names
    the mismatch (with the command to rerun) when they do not."""
    rep = json.loads((Path(nested.__file__).parent / "models" / "report_heart.json").read_text())
    nest = nested_stub(
        rep,
        "heart",
        8,
        pooled={"auc_real": 0.9123, "mae_degraded": 0.0811},
        auc_real_mean=0.91,
        pooled_reliability=[],
    )
    nest["folds"][0]["auc_real"] = 0.91
    (tmp_path / "nested_heart.json").write_text(json.dumps(nest))
    write_model_card(tmp_path / "MODEL_CARD_heart.md", rep)
    card = (tmp_path / "MODEL_CARD_heart.md").read_text()
    assert (
        "### Nested patient-grouped 5-fold CV" in card
        and "nested CV of the whole procedure, pooled |" in card
    )
    assert "| AUC good/poor, full recordings | >= 0.90 |" in card and "| 0.9123 |" in card
    # several fold assignments: the table gives the first one's figure and the mean +- std of all,
    # and the limitations weigh both
    many = {
        **nest,
        "assignments": [{"fold_seed": 1}, {"fold_seed": 2}],
        "repeated": {"n": 2, "auc_real": {"mean": 0.8921, "std": 0.0202, "values": [0.9123, 0.8719]}},
    }
    (tmp_path / "nested_heart.json").write_text(json.dumps(many))
    write_model_card(tmp_path / "MODEL_CARD_heart.md", rep)
    card = (tmp_path / "MODEL_CARD_heart.md").read_text()
    assert "| 0.9123 (0.8921 +- 0.0202) |" in card and "(first assignment; mean +- std over 2)" in card
    assert "Over 2 fold assignments (seeds 1, 2), pooled: auc_real 0.8921 +- 0.0202" in card
    assert "not on the split and the nested CV averaged over its 2 fold assignments**" in card
    nest["budget"] = {**nest["budget"], "generations": 1}
    (tmp_path / "nested_heart.json").write_text(json.dumps(nest))
    write_model_card(tmp_path / "MODEL_CARD_heart.md", rep)
    card = (tmp_path / "MODEL_CARD_heart.md").read_text()
    assert "### Nested" not in card and "0.9123" not in card
    assert "differ in: budget" in card and "python -m auscultate.estimators.nested --structure heart" in card
    assert nested.matches(nest, rep) == ["budget"]
    # a budget recorded before the selection rule was an option means the inner-CV rule
    old = {**nest, "budget": {k: v for k, v in rep["budget"].items() if k != "selection"}}
    assert nested.matches(old, {**rep, "budget": {**rep["budget"], "selection": "inner-cv"}}) == []
    assert nested.matches(old, {**rep, "budget": {**rep["budget"], "selection": "average"}}) == ["budget"]


def test_card_shows_a_nested_run_that_differs_only_in_the_time_limit_with_a_caveat(tmp_path: Path) -> None:
    """The time limit changes a result only where it cut the search: a nested report made with another
    ``max_time_mins`` (and nothing else) is shown, saying whether its folds were clock-bound."""
    rep = json.loads((Path(nested.__file__).parent / "models" / "report_heart.json").read_text())
    nest = nested_stub(
        rep,
        "heart",
        8,
        budget={**rep["budget"], "max_time_mins": rep["budget"]["max_time_mins"] / 3},
        pooled={"auc_real": 0.9123, "mae_degraded": 0.0811},
    )
    fold = {**nest["folds"][0], "auc_real": 0.91}

    def card_for(n: dict[str, object]) -> str:
        (tmp_path / "nested_heart.json").write_text(json.dumps(n))
        write_model_card(tmp_path / "MODEL_CARD_heart.md", rep)
        return (tmp_path / "MODEL_CARD_heart.md").read_text()

    assert nested.matches(nest, rep) == ["budget"]
    card = card_for(nest)  # an old run: not known
    assert "### Nested" in card and "| 0.9123 |" in card and "that is not known" in card
    assert f"Made with `--max-time-mins {rep['budget']['max_time_mins'] / 3:g}`" in card
    card = card_for({**nest, "folds": [{**fold, "tpot_clock_bound": False}]})
    assert "no outer fold's search was clock-bound" in card
    card = card_for({**nest, "folds": [{**fold, "tpot_clock_bound": True}]})
    assert "1 outer fold(s) were clock-bound" in card
    # the time limit and anything else: not shown
    other = {**nest, "budget": {**nest["budget"], "population": 2}}
    card = card_for(other)
    assert "### Nested" not in card and "differ in: budget" in card


def test_candidate_average_scores_as_the_voting_regressor_does() -> None:
    """The candidates' held-out scores are those a ``VotingRegressor`` of the same fitted members gives,
    on whole rows and by windows (column selection included)."""
    from sklearn.ensemble import ExtraTreesRegressor, VotingRegressor
    from sklearn.linear_model import Ridge

    from auscultate.estimators.core import WindowRule
    from auscultate.estimators.evaluate import predict_scores

    rng = np.random.default_rng(3)
    X = rng.standard_normal((200, 6))
    y = np.clip(0.5 + 0.2 * X[:, 0] - 0.1 * X[:, 2], 0, 1)
    cols = [0, 2, 4]
    members = [Ridge().fit(X[:, cols], y), ExtraTreesRegressor(20, random_state=0).fit(X[:, cols], y)]
    vote = VotingRegressor([("r", Ridge()), ("e", ExtraTreesRegressor(20, random_state=0))]).fit(
        X[:, cols], y
    )
    flagged = np.zeros(10, dtype=bool)
    flagged[3] = True
    got = nested._predict_mean(members, X[:10][:, cols], flagged, None, cols, None)
    assert np.allclose(got, predict_scores(vote, X[:10][:, cols], flagged), atol=1e-12) and got[3] == 0.0
    wins = [rng.standard_normal((int(n), 6)) for n in rng.integers(1, 5, size=10)]
    rule = WindowRule(3.0, 3.0, 0.25)
    got_w = nested._predict_mean(members, X[:10][:, cols], flagged, wins, cols, rule)
    want_w = predict_scores(vote, X[:10][:, cols], flagged, [w[:, cols] for w in wins], rule)
    assert np.allclose(got_w, want_w, atol=1e-12)


def test_merged_parts_equal_one_run_of_both_assignments(tmp_path: Path) -> None:
    """Assignments run side by side and merged give the report of one run covering both; parts of other
    settings, or of the same assignment, are refused with the reason."""
    both = _tiny(tmp_path, outer_folds=2, assignments=2)
    a = _tiny(tmp_path, outer_folds=2, first_assignment=0)
    b = _tiny(tmp_path, outer_folds=2, first_assignment=1)
    merged = nested.merge([b, a], command="merge")
    assert [r["fold_seed"] for r in merged["assignments"]] == [1, 2]
    for key in ("pooled", "folds", "repeated", "auc_real_mean", "budget", "data_hashes"):
        got, want = json.dumps(merged[key], sort_keys=True), json.dumps(both[key], sort_keys=True)
        assert got == want, key
    assert merged["command"].endswith("&& merge") and merged["repeated"]["n"] == 2
    with pytest.raises(ValueError, match="same fold assignment"):
        nested.merge([a, a])
    other = {**b, "budget": {**b["budget"], "generations": 2}}
    with pytest.raises(ValueError, match="differ in: budget"):
        nested.merge([a, other])
    with pytest.raises(ValueError, match="not a nested CV report"):
        nested.merge([a, {"pooled": {}}])
    # the CLI: writes the merged file; a bad part is a one-line error, nothing written
    (tmp_path / "a.json").write_text(json.dumps(a))
    (tmp_path / "b.json").write_text(json.dumps(b))
    out = tmp_path / "m" / "nested_heart.json"
    assert nested.main(["merge", str(out), str(tmp_path / "a.json"), str(tmp_path / "b.json")]) == 0
    assert json.loads(out.read_text())["repeated"] == json.loads(json.dumps(both["repeated"]))
    (tmp_path / "bad.json").write_text("{not json")
    bad = tmp_path / "n" / "x.json"
    assert nested.main(["merge", str(bad), str(tmp_path / "bad.json")]) == 2 and not bad.exists()


def test_lung_candidates_table_shows_the_mae_alone(tmp_path: Path) -> None:
    """Without real labels there is no AUC: the candidates table (in the card's details) gives the MAE
    only, not 'n/a / n/a'."""
    rep = json.loads((Path(nested.__file__).parent / "models" / "report_lung.json").read_text())
    cands = [
        {"candidate": "family 1 of TPOT's best", "auc_real": None, "auc_crop4": None, "mae_degraded": 0.0682},
        {"candidate": "best 2 averaged", "auc_real": None, "auc_crop4": None, "mae_degraded": 0.0742},
    ]
    nest = nested_stub(
        rep,
        "lung",
        20,
        pooled={"mae_degraded": 0.0735},
        mae_degraded_mean=0.0595,
        pooled_reliability=[],
        assignments=[{"fold_seed": 1, "candidates_pooled": cands}],
    )
    (tmp_path / "nested_lung.json").write_text(json.dumps(nest))
    write_model_card(tmp_path / "MODEL_CARD_lung.md", rep)
    card = (tmp_path / "DETAILS_lung.md").read_text()
    assert "| family 1 of TPOT's best | 0.0682 |" in card and "| best 2 averaged | 0.0742 |" in card
    assert "n/a / n/a" not in card and "pooled MAE on the degradations per fold assignment" in card
