"""Training with a tiny TPOT budget, dataset loaders, model files (no TPOT at load time)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

import auscultate.adapters.sim.sound as sim
from auscultate.estimators import ModelError, load_model
from auscultate.estimators.datasets import (
    DatasetError,
    load_circor,
    load_icbhi,
    load_labeled_folder,
    load_pascal,
    load_physionet2016,
)

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason=f"real data bundle not found at {DATA}")


def _labeled_folder(root: Path, n: int = 12) -> Path:
    rng = np.random.default_rng(0)
    rows = ["file,quality,patient"]
    for i in range(n):
        q = i / (n - 1)
        x = sim.synthesize("heart", q, 4.0, 4000, rng)
        sf.write(root / f"r{i}.wav", x, 4000)
        rows.append(f"r{i}.wav,{q:.3f},p{i}")
    (root / "labels.csv").write_text("\n".join(rows) + "\n")
    return root


def test_labeled_folder_loader(tmp_path: Path) -> None:
    recs = load_labeled_folder(_labeled_folder(tmp_path, 4))
    assert len(recs) == 4 and recs[-1].quality == pytest.approx(1.0)
    (tmp_path / "labels.csv").write_text("file,quality\nr0.wav,1.7\n")
    with pytest.raises(DatasetError, match="outside"):
        load_labeled_folder(tmp_path)
    (tmp_path / "labels.csv").write_text("file,quality\nmissing.wav,0.5\n")
    with pytest.raises(DatasetError, match="not found"):
        load_labeled_folder(tmp_path)
    (tmp_path / "labels.csv").write_text("name,score\nr0.wav,0.5\n")
    with pytest.raises(DatasetError, match="columns"):
        load_labeled_folder(tmp_path)
    with pytest.raises(DatasetError, match="labels.csv"):
        load_labeled_folder(tmp_path / "..")


@pytest.mark.parametrize(
    "loader", [load_pascal, load_circor, load_physionet2016, load_icbhi, load_labeled_folder]
)
def test_loaders_reject_missing_folder(tmp_path: Path, loader: object) -> None:
    with pytest.raises(DatasetError, match="does not exist"):
        loader(tmp_path / "nope")  # type: ignore[operator]


@needs_data
def test_real_loaders() -> None:
    pascal = load_pascal(DATA / "heart" / "pascal_chsc2011")
    assert len(pascal) == 168
    assert sum(r.good is False for r in pascal) == 86 and sum(r.good is True for r in pascal) == 82
    assert len({r.patient for r in pascal}) < len(pascal)  # several recordings per set_b patient
    circor = load_circor(DATA / "heart" / "circor_2022")
    assert len(circor) == 90 and sum(r.weak["murmur_unknown"] for r in circor) == 34
    assert all(0.0 <= r.weak["segmented_fraction"] <= 1.0 for r in circor)
    pn = load_physionet2016(DATA / "heart" / "physionet2016")
    assert len(pn) == 48
    icbhi = load_icbhi(DATA / "lung" / "icbhi2017")
    assert len(icbhi) == 10 and len({r.patient for r in icbhi}) == 5


def test_tiny_tpot_training_round_trip(tmp_path: Path) -> None:
    """Train on a labelled folder + simulator with a tiny TPOT budget, as the command line does (the
    card rendered from the report after training); the model loads without TPOT."""
    import json

    from auscultate.estimators.spec import TrainSpec
    from auscultate.estimators.train import run_train

    (tmp_path / "lab").mkdir()
    folder = _labeled_folder(tmp_path / "lab")
    out = tmp_path / "models"
    spec = TrainSpec(
        "heart",
        no_data=True,
        out=out,
        generations=2,
        population=4,
        cv=2,
        max_time_mins=0.5,
        seed=0,
        n_degrade=6,
        n_sim=16,
        labeled=folder,
        sim_module="auscultate.adapters.sim.sound",
        selection="inner-cv",
        window_seconds=0.0,
    )
    assert run_train(spec, "tiny", progress=False) == 0
    rep = json.loads((out / "report_heart.json").read_text())
    assert (out / "heart.joblib").is_file() and (out / "MODEL_CARD_heart.md").is_file()
    assert rep["command"] == "tiny" and "](STUDIES_heart.md)" in (out / "MODEL_CARD_heart.md").read_text()
    assert rep["n_train_rows"] > 10
    sel = rep["selection"]
    assert 1 <= sel["tpot_generations_reached"] <= sel["tpot_generations_asked"] == 2, sel
    assert isinstance(sel["tpot_clock_bound"], bool)
    assert sel["tpot_unevaluated_by_clock"] >= 0 and sel["tpot_eval_timeouts"] >= 0
    est = load_model(out / "heart.joblib")
    x = sim.synthesize("heart", 0.9, 4.0, 4000, np.random.default_rng(5))
    s1, s2 = est.score(x, 4000), est.score(x, 4000)
    assert s1 == s2 and 0.0 <= s1.quality <= 1.0
    code = (
        "import sys; from estimators import load_model; import numpy as np;"
        f"m = load_model({str(out / 'heart.joblib')!r});"
        "m.score(np.random.default_rng(0).standard_normal(8000), 4000);"
        "assert 'tpot' not in sys.modules, 'tpot imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO, timeout=120)


def test_search_record_counts_what_the_clock_cut() -> None:
    """TPOT marks a pipeline that the overall limit cancelled with no score and no error, and one its
    per-pipeline limit stopped with ``TIMEOUT``; a failed one (``INVALID``) is the pipeline's own fault."""
    import pandas as pd

    from auscultate.estimators.train import search_record

    obj = "mean_absolute_error"
    full = pd.DataFrame(
        {
            "Generation": [0.0, 0.0, 1.0, 1.0],
            obj: [-0.1, -0.2, -0.15, np.nan],
            "Eval Error": [None, None, None, "INVALID"],
        }
    )
    assert search_record(full, obj) == {
        "tpot_generations_reached": 2,
        "tpot_unevaluated_by_clock": 0,
        "tpot_eval_timeouts": 0,
    }
    # the limit passed in generation 2: one pipeline cancelled, one timed out
    cut = pd.concat(
        [
            full,
            pd.DataFrame(
                {
                    "Generation": [2.0, 2.0, 2.0],
                    obj: [-0.1, np.nan, np.nan],
                    "Eval Error": [None, None, "TIMEOUT"],
                }
            ),
        ],
        ignore_index=True,
    )
    assert search_record(cut, obj) == {
        "tpot_generations_reached": 3,
        "tpot_unevaluated_by_clock": 1,
        "tpot_eval_timeouts": 1,
    }
    assert search_record(None, obj)["tpot_generations_reached"] == 0


def test_card_says_whether_the_clock_shaped_the_search() -> None:
    from auscultate.estimators.card import _search_sentence

    base = {"tpot_generations_reached": 20, "tpot_generations_asked": 20}
    assert "fewer would mean" in _search_sentence(base)  # an older report
    free = _search_sentence(
        {**base, "tpot_clock_bound": False, "tpot_unevaluated_by_clock": 0, "tpot_eval_timeouts": 0}
    )
    assert "did not shape" in free and "shaped this search" not in free
    bound = _search_sentence(
        {**base, "tpot_clock_bound": True, "tpot_unevaluated_by_clock": 7, "tpot_eval_timeouts": 0}
    )
    assert "left 7 pipeline(s) unevaluated" in bound and "shaped this search" in bound
    assert _search_sentence({}) == ""


def test_training_warns_when_the_clock_shaped_the_search(monkeypatch: pytest.MonkeyPatch) -> None:
    """A clock-bound search is said on the console, not only in the report."""
    from sklearn.linear_model import Ridge

    from auscultate.estimators import train as tr
    from auscultate.estimators.corpus import Sample
    from auscultate.estimators.features import FEATURE_NAMES
    from auscultate.estimators.spec import TrainSpec

    def fake_tpot(X: np.ndarray, y: np.ndarray, *a: object, **k: object) -> tuple[object, dict[str, object]]:
        rec = {"tpot_generations_reached": 3, "tpot_unevaluated_by_clock": 5, "tpot_eval_timeouts": 0}
        return Ridge().fit(X, y), {**rec, "tpot_clock_bound": bound}

    monkeypatch.setattr(tr, "fit_tpot", fake_tpot)
    rng = np.random.default_rng(0)
    samples = [
        Sample(np.zeros(8), 4000, float(q), f"g{i % 4}", "degraded", "d")
        for i, q in enumerate(rng.random(20))
    ]
    X = rng.standard_normal((20, len(FEATURE_NAMES)))
    spec = TrainSpec(
        "heart",
        generations=8,
        population=4,
        cv=2,
        max_time_mins=1.0,
        n_jobs=1,
        seed=0,
        features="all",
        families=1,
    )
    warned = {}
    for bound in (True, False):
        said: list[str] = []
        tr.fit_procedure(samples, X, np.zeros(20, bool), np.ones(20, bool), spec=spec, log=said.append)
        warned[bound] = [m for m in said if m.startswith("warning: the clock shaped")]
    assert not warned[False]
    assert len(warned[True]) == 1 and "3 of 8 generations, 5 pipelines left unevaluated" in warned[True][0]


def test_load_model_errors(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match="does not exist"):
        load_model(tmp_path / "none.joblib")
    bad = tmp_path / "bad.joblib"
    bad.write_bytes(b"garbage")
    with pytest.raises(ModelError):
        load_model(bad)
    import joblib

    joblib.dump({"format": "something-else"}, tmp_path / "other.joblib")
    with pytest.raises(ModelError, match="not an auscultate"):
        load_model(tmp_path / "other.joblib")


def test_grouped_cv_repeats_fold_assignments_and_keeps_patients_apart() -> None:
    """The repeated pooled figures come from different fold assignments (so they differ), the first one
    is the reported pooled figure, and no patient's rows are split across folds."""
    from sklearn.linear_model import Ridge

    from auscultate.estimators.corpus import Sample, dataset_folds
    from auscultate.estimators.train import group_cv

    rng = np.random.default_rng(3)
    samples, rows, ys = [], [], []
    for p in range(30):
        for j in range(4):
            good = bool((p + j) % 2)
            q = 0.8 if good else 0.25
            kind = "real" if j < 2 else "degraded"
            samples.append(
                Sample(
                    np.zeros(1), 4000, q, f"pascal_p{p}", kind, "pascal", good if j < 2 else None, "normal"
                )
            )
            rows.append([q + rng.normal(0, 0.25), rng.normal()])
            ys.append(q)
    X, y = np.array(rows), np.array(ys)
    groups = [s.group for s in samples]
    folds = dataset_folds(groups, 5, 7)
    for g in set(groups):
        assert len({int(f) for f, gg in zip(folds, groups, strict=True) if gg == g}) == 1
    summary = group_cv(Ridge(), X, y, np.zeros(len(y), dtype=bool), samples, 5, 0, repeats=4)
    rep = summary["repeated"]
    assert rep["n"] == 4 and len(rep["auc_real"]["values"]) == 4
    assert rep["auc_real"]["values"][0] == pytest.approx(summary["pooled"]["auc_real"])
    assert len(set(rep["auc_real"]["values"])) > 1 and rep["auc_real"]["std"] > 0
    assert 0.6 < rep["auc_real"]["mean"] <= 1.0 and len(summary["folds"]) == 5


def test_scorable_auc_leaves_flagged_recordings_out() -> None:
    """A good recording the estimator flags (scored 0 by rule) costs ``auc_real`` its rank, not
    ``auc_real_scorable``; the flagged ones are counted, and a wrong-length mask is an error."""
    from auscultate.estimators.corpus import Sample
    from auscultate.estimators.evaluate import evaluate_predictions

    good = [True, True, True, False, False, False]
    samples = [
        Sample(np.zeros(1), 4000, 0.8 if g else 0.25, f"pascal_p{i}", "real", "pascal", g)
        for i, g in enumerate(good)
    ]
    pred = np.array([0.0, 0.7, 0.8, 0.3, 0.4, 0.5])  # the first good one is flagged: 0 by rule
    flagged = np.array([True, False, False, False, False, False])
    res = evaluate_predictions(samples, pred, flagged)
    assert res["auc_real"] == pytest.approx(6 / 9)
    assert res["auc_real_scorable"] == pytest.approx(1.0) and res["n_real_flagged"] == 1
    plain = evaluate_predictions(samples, pred)
    assert plain["auc_real_scorable"] == plain["auc_real"] and plain["n_real_flagged"] == 0
    with pytest.raises(ValueError, match="flagged has 2 entries for 6 samples"):
        evaluate_predictions(samples, pred, [True, False])


def test_choose_candidate_rule() -> None:
    """Highest AUC among the candidates near the lowest MAE; a better AUC far off in MAE loses."""
    from auscultate.estimators.train import TrainError, choose_candidate

    cands = [
        {"members": [0], "mae": 0.080, "auc": 0.88},
        {"members": [1], "mae": 0.082, "auc": 0.90},
        {"members": [0, 1], "mae": 0.079, "auc": 0.90},
        {"members": [2], "mae": 0.120, "auc": 0.95},
    ]
    assert choose_candidate(cands, 0.05)["members"] == [1]  # tie on AUC: fewer members
    assert choose_candidate(cands, 0.01)["members"] == [0, 1]  # [1] is now too far in MAE
    no_auc = [dict(c, auc=None) for c in cands]
    assert choose_candidate(no_auc, 0.05)["members"] == [0, 1]  # lowest MAE
    with pytest.raises(TrainError, match="no candidate"):
        choose_candidate([], 0.05)
    # the fixed rule takes the mean of all families, whatever the inner figures
    assert choose_candidate(cands, 0.05, "average")["members"] == [0, 1]
    with pytest.raises(TrainError, match="selection rule must be one of average, inner-cv"):
        choose_candidate(cands, 0.05, "best")


def test_selection_rule_defaults_and_errors() -> None:
    """Heart averages its families by default, lung keeps the inner-CV choice; a bad rule is a one-line
    error naming the choices."""
    from auscultate.estimators.spec import TrainSpec, build_parser, spec_from_args
    from auscultate.estimators.train import TrainError, check_arguments

    def parse(argv: list[str]) -> TrainSpec:
        return spec_from_args(TrainSpec, build_parser(TrainSpec, "train", "").parse_args(argv))

    heart = parse(["--structure", "heart"])
    lung = parse(["--structure", "lung"])
    assert heart.selection_rule == "average" and lung.selection_rule == "inner-cv"
    asked = parse(["--structure", "heart", "--selection", "inner-cv"])
    assert asked.selection_rule == "inner-cv"
    with pytest.raises(TrainError, match="selection must be one of average, inner-cv, got 'best'"):
        check_arguments("heart", None, "all", "best")


def test_select_model_scores_families_and_their_average() -> None:
    """select_model fits what it chose, on inner-CV out-of-fold figures; an average is a VotingRegressor
    whose fast prediction path equals predict()."""
    from sklearn.ensemble import ExtraTreesRegressor, VotingRegressor
    from sklearn.linear_model import Ridge
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    from auscultate.estimators.core import QualityEstimator
    from auscultate.estimators.corpus import dataset_folds
    from auscultate.estimators.train import select_model

    rng = np.random.default_rng(0)
    n = 240
    y = rng.uniform(0.0, 0.8, n)
    good: list[bool | None] = [None] * n
    for i in range(0, 60):
        good[i] = bool(i % 2)
        y[i] = 0.8 if good[i] else 0.25
    X = np.column_stack([y + 0.05 * rng.standard_normal(n), rng.standard_normal((n, 3))])
    groups = [f"p_{i // 4}" for i in range(n)]
    folds = dataset_folds(groups, 4, 0)
    table = [
        {"family": "Ridge", "inner_mae": 0.05, "pipeline": make_pipeline(StandardScaler(), Ridge())},
        {"family": "ExtraTrees", "inner_mae": 0.06, "pipeline": ExtraTreesRegressor(20, random_state=0)},
    ]
    model, rec = select_model(table, X, y, folds, good, mae_tol=0.05)
    assert [c["families"] for c in rec["candidates"]] == [["Ridge"], ["ExtraTrees"], ["Ridge", "ExtraTrees"]]
    assert all(0.9 < c["auc"] <= 1.0 for c in rec["candidates"])
    best = min(c["mae"] for c in rec["candidates"])
    chosen = next(c for c in rec["candidates"] if c["families"] == rec["chosen"])
    assert chosen["mae"] <= best * 1.05
    pred = model.predict(X)
    assert np.mean(np.abs(pred - y)) < 0.06  # fitted on all rows
    vote = VotingRegressor([("r", table[0]["pipeline"]), ("e", table[1]["pipeline"])]).fit(X, y)
    est = QualityEstimator("heart", vote)
    assert np.allclose(est.predict_features(X[:5]), np.clip(vote.predict(X[:5]), 0.0, 1.0), atol=1e-12)
    _, rec_mae = select_model(table, X, y, folds, None)
    assert rec_mae["rule"].startswith("lowest inner-CV MAE")
    # the fixed average: the same candidates scored and recorded, the mean of both families fitted
    avg, rec_avg = select_model(table, X, y, folds, good, rule="average")
    assert rec_avg["chosen"] == ["Ridge", "ExtraTrees"] and rec_avg["selection"] == "average"
    assert rec_avg["candidates"] == rec["candidates"]
    assert rec_avg["rule"].startswith("the unweighted average of the best 2 families")
    assert isinstance(avg, VotingRegressor)
    assert np.allclose(avg.predict(X[:5]), vote.predict(X[:5]), atol=1e-12)


@pytest.mark.parametrize(("weights", "p"), [("distance", 1), ("uniform", 2), ("distance", 2)])
def test_fast_knn_path_matches_predict(weights: str, p: int) -> None:
    from sklearn.neighbors import KNeighborsRegressor

    from auscultate.estimators.core import _predict_fast

    rng = np.random.default_rng(1)
    X = rng.standard_normal((300, 6))
    y = X[:, 0] + 0.1 * rng.standard_normal(300)
    knn = KNeighborsRegressor(7, weights=weights, p=p).fit(X, y)
    q = np.vstack([rng.standard_normal((20, 6)), X[:3]])  # 3 rows at distance 0 from a training row
    assert np.allclose(_predict_fast(knn, q), knn.predict(q), rtol=0, atol=1e-12)


def test_hist_gradient_boosting_scores_with_predicts_values_without_openmp() -> None:
    """The scoring path walks HistGradientBoosting's trees in numpy (no OpenMP parallel region per
    iteration, which on a loaded machine waited for a busy core) and gives predict's values bit for bit;
    rows with NaN go through the compiled kernel on one thread, also bit for bit."""
    from sklearn.ensemble import HistGradientBoostingRegressor

    import auscultate.estimators.core as core

    rng = np.random.default_rng(2)
    X = rng.standard_normal((400, 5))
    y = X[:, 0] - X[:, 1] ** 2 + 0.1 * rng.standard_normal(400)
    X[rng.random(X.shape) < 0.05] = np.nan  # trees learn where missing values go
    hgb = HistGradientBoostingRegressor(max_iter=40, random_state=0).fit(X, y)
    q = np.vstack([rng.standard_normal((7, 5)), X[:20][np.isfinite(X[:20]).all(axis=1)]])
    thr = hgb._predictors[0][0].nodes
    split = thr[~thr["is_leaf"].astype(bool)][0]
    q[0, split["feature_idx"]] = split["num_threshold"]  # exactly on a threshold: goes left
    calls: list[int] = []
    real = hgb.predict

    def spy(x: np.ndarray) -> np.ndarray:
        calls.append(len(x))
        return real(x)

    hgb.predict = spy  # type: ignore[method-assign]
    assert np.array_equal(core._predict_fast(hgb, q), real(q)) and calls == []
    qn = q.copy()
    qn[1, 2] = np.nan
    assert np.array_equal(core._predict_fast(hgb, qn), real(qn)) and calls == []


@pytest.mark.parametrize("kind", ["extra", "forest"])
def test_fast_forest_path_matches_predict(kind: str) -> None:
    from sklearn.ensemble import ExtraTreesRegressor, RandomForestRegressor

    from auscultate.estimators.core import _predict_fast

    rng = np.random.default_rng(4)
    X = rng.standard_normal((300, 6))
    y = X[:, 0] + np.sin(3 * X[:, 1]) + 0.1 * rng.standard_normal(300)
    cls = ExtraTreesRegressor if kind == "extra" else RandomForestRegressor
    model = cls(n_estimators=30, random_state=0).fit(X, y)
    q = np.vstack([rng.standard_normal((20, 6)), X[:5]])
    t = model.estimators_[0].tree_
    q[0, t.feature[0]] = t.threshold[0]  # on the root's threshold (compared as float32 vs float64)
    assert np.array_equal(_predict_fast(model, q), model.predict(q))
    for row in q[:4]:
        assert np.array_equal(_predict_fast(model, row[None, :]), model.predict(row[None, :]))


class _Spy:
    """A regressor that records the rows it is fitted on and asked to predict (column 2: augmented?,
    column 3: patient number), and predicts column 0."""

    fitted: list[np.ndarray] = []
    predicted: list[np.ndarray] = []

    def get_params(self, deep: bool = True) -> dict[str, object]:
        return {}

    def set_params(self, **params: object) -> _Spy:
        return self

    def fit(self, X: np.ndarray, y: np.ndarray) -> _Spy:
        _Spy.fitted.append(X.copy())
        return self

    def predict(self, X: np.ndarray) -> np.ndarray:
        _Spy.predicted.append(X.copy())
        return X[:, 0]


def test_grouped_cv_trains_on_augmented_copies_and_never_scores_them() -> None:
    """Every fold's model sees the augmented copies of its training patients only, and no augmented
    copy is ever predicted or counted in the metrics."""
    from auscultate.estimators.corpus import Sample
    from auscultate.estimators.train import group_cv

    samples, rows = [], []
    for p in range(10):
        for kind in ("degraded", "degraded", "augmented", "augmented", "augmented"):
            samples.append(Sample(np.zeros(1), 4000, 0.5, f"icbhi_{p}", kind, "icbhi", None, "noise@0.3"))
            rows.append([0.4, 0.0, float(kind == "augmented"), float(p)])
    X, y = np.array(rows), np.full(len(rows), 0.5)
    _Spy.fitted, _Spy.predicted = [], []
    summary = group_cv(_Spy(), X, y, np.zeros(len(y), dtype=bool), samples, 5, 0, repeats=2)
    assert summary["pooled"]["n_degraded"] == 20 and summary["pooled"]["n"] == 20
    assert summary["pooled"]["mae_degraded"] == pytest.approx(0.1)
    assert len(_Spy.fitted) == len(_Spy.predicted) == 10
    for fit, pred in zip(_Spy.fitted, _Spy.predicted, strict=True):
        assert not pred[:, 2].any(), "an augmented copy was scored"
        assert fit[:, 2].sum() == 3 * 8, "each fold trains on the 8 training patients' augmented copies"
        assert not set(fit[:, 3]) & set(pred[:, 3]), "a test patient's rows were trained on"


@needs_data
def test_augmented_copies_leave_the_evaluated_corpus_unchanged() -> None:
    """``n_augment`` appends training-only copies from their own random stream: the rest of the corpus
    is the same sample for sample, and the copies carry their source's patient and a graded label."""
    from auscultate.estimators.corpus import GOOD_Q, build_corpus

    kw = dict(seed=0, n_degrade=2, n_sim=3, max_sources=2, sim_module=sim)
    plain = build_corpus("lung", DATA, **kw)  # type: ignore[arg-type]
    more = build_corpus("lung", DATA, n_augment=3, **kw)  # type: ignore[arg-type]
    aug = [s for s in more if s.kind == "augmented"]
    rest = [s for s in more if s.kind != "augmented"]
    assert len(rest) == len(plain) and len(aug) == 3 * sum(s.kind == "degraded" for s in plain) // 2
    for a, b in zip(plain, rest, strict=True):
        assert (a.kind, a.group, a.detail, a.quality) == (b.kind, b.group, b.detail, b.quality)
        assert np.array_equal(a.audio, b.audio)
    assert {s.group for s in aug} == {s.group for s in plain if s.kind == "degraded"}
    for s in aug:
        level = float(s.detail.split("@")[1])
        assert s.quality == pytest.approx(GOOD_Q * (1 - level), abs=0.006)


@pytest.mark.parametrize("clip", [False, True])
def test_fast_scaler_transforms_match_sklearn(clip: bool) -> None:
    from sklearn.preprocessing import MaxAbsScaler, MinMaxScaler, StandardScaler

    from auscultate.estimators.core import _transform_fast

    rng = np.random.default_rng(6)
    X = rng.standard_normal((50, 5)) * [1, 10, 0.1, 3, 100] + [0, 5, -1, 0, 50]
    q = rng.standard_normal((9, 5)) * 200
    scalers = [StandardScaler(), StandardScaler(with_mean=False), MaxAbsScaler(clip=clip)]
    scalers += [MinMaxScaler(clip=clip), MinMaxScaler((-1, 2))]
    for sc in scalers:
        sc.fit(X)
        q0 = q.copy()
        got = _transform_fast(sc, q)
        assert np.array_equal(got, sc.transform(q)) and np.array_equal(q, q0)  # input left as it was
