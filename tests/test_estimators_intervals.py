"""Patient-clustered bootstrap intervals of the target metrics, and how the model card shows them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from sklearn.metrics import roc_auc_score

from auscultate.estimators.card import write_model_card
from auscultate.estimators.corpus import Sample
from auscultate.estimators.evaluate import _rank_auc, bootstrap_intervals, evaluate_predictions

MODELS = Path(__file__).resolve().parents[1] / "estimators" / "models"


def _real(n_patients: int, per_patient: int, rng: np.random.Generator) -> tuple[list[Sample], np.ndarray]:
    """Real labelled recordings: a patient's recordings share its label and, mostly, its score."""
    samples, pred = [], []
    for p in range(n_patients):
        good = bool(p % 2)
        centre = rng.normal(0.6 if good else 0.45, 0.12)
        for _ in range(per_patient):
            samples.append(
                Sample(np.zeros(1), 4000, 0.8 if good else 0.25, f"pascal_p{p}", "real", "pascal", good)
            )
            pred.append(centre + rng.normal(0.0, 0.02))
    return samples, np.array(pred)


def test_rank_auc_is_roc_auc_with_ties() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        y = rng.random(40) < 0.4
        s = np.round(rng.random(40), 1)  # many ties
        if y.any() and not y.all():
            assert _rank_auc(y, s) == pytest.approx(roc_auc_score(y, s), abs=1e-12)
    assert _rank_auc(np.ones(5, dtype=bool), np.arange(5.0)) is None


def test_intervals_hold_the_figure_are_seeded_and_shrink_with_more_patients() -> None:
    rng = np.random.default_rng(0)
    samples, pred = _real(40, 3, rng)
    point = evaluate_predictions(samples, pred)["auc_real"]
    ci = bootstrap_intervals(samples, pred, keys=("auc_real",), n_boot=500, seed=1)["auc_real"]
    assert ci["lo"] < point < ci["hi"] and ci["n_groups"] == 40 and ci["n_boot"] == 500
    assert bootstrap_intervals(samples, pred, keys=("auc_real",), n_boot=500, seed=1)["auc_real"] == ci
    assert bootstrap_intervals(samples, pred, keys=("auc_real",), n_boot=500, seed=2)["auc_real"] != ci
    many, mpred = _real(400, 3, np.random.default_rng(0))
    wide = ci["hi"] - ci["lo"]
    narrow = bootstrap_intervals(many, mpred, keys=("auc_real",), n_boot=500, seed=1)["auc_real"]
    assert narrow["hi"] - narrow["lo"] < 0.6 * wide
    # a perfect ranking stays perfect in every draw
    perfect = np.array([0.9 if s.good else 0.1 for s in samples])
    assert bootstrap_intervals(samples, perfect, keys=("auc_real",), n_boot=200)["auc_real"]["lo"] == 1.0


def test_intervals_resample_patients_not_recordings() -> None:
    """A patient's recordings move together: treating each recording as its own patient would make the
    interval too narrow. The clustered interval of 6 near-copies per patient is as wide as that of one
    recording per patient, and wider than the same rows bootstrapped one by one."""
    samples, pred = _real(30, 6, np.random.default_rng(1))
    clustered = bootstrap_intervals(samples, pred, keys=("auc_real",), n_boot=800)["auc_real"]
    rows = [
        Sample(s.audio, s.rate, s.quality, f"pascal_r{i}", s.kind, s.dataset, s.good)
        for i, s in enumerate(samples)
    ]
    by_row = bootstrap_intervals(rows, pred, keys=("auc_real",), n_boot=800)["auc_real"]
    single = bootstrap_intervals(samples[::6], pred[::6], keys=("auc_real",), n_boot=800)["auc_real"]
    width = {k: v["hi"] - v["lo"] for k, v in (("c", clustered), ("r", by_row), ("s", single))}
    assert width["c"] > 1.8 * width["r"], width
    assert width["c"] == pytest.approx(width["s"], rel=0.35), width


def test_degradation_mae_interval_and_what_gives_none() -> None:
    rng = np.random.default_rng(2)
    deg = [
        Sample(np.zeros(1), 4000, float(q), f"circor_p{i // 4}", "degraded", "circor", detail="ambient@0.5")
        for i, q in enumerate(rng.uniform(0, 0.8, 48))
    ]
    pred = np.array([s.quality for s in deg]) + rng.normal(0, 0.08, 48)
    mae = evaluate_predictions(deg, pred)["mae_degraded"]
    out = bootstrap_intervals(deg, pred, n_boot=300)
    assert set(out) == {"mae_degraded"}  # no real recordings: no AUC interval
    assert (
        out["mae_degraded"]["lo"] < mae < out["mae_degraded"]["hi"] and out["mae_degraded"]["n_groups"] == 12
    )
    assert bootstrap_intervals(deg[:16], pred[:16], n_boot=300) == {}  # 4 patients: too few to resample
    with pytest.raises(ValueError, match="pred has 3 entries for 48 samples"):
        bootstrap_intervals(deg, pred[:3])
    with pytest.raises(ValueError, match="no interval for 'auc_weak_circor'"):
        bootstrap_intervals(deg, pred, keys=("auc_weak_circor",))
    with pytest.raises(ValueError, match="level must be in"):
        bootstrap_intervals(deg, pred, level=95)


def test_card_shows_the_intervals_and_weighs_the_target_against_them(tmp_path: Path) -> None:
    rep = json.loads((MODELS / "report_heart.json").read_text())
    rep["model_intervals"] = {"auc_real": {"lo": 0.7512, "hi": 0.9544, "n_groups": 30, "n_boot": 2000}}
    rep["group_cv"]["pooled_intervals"] = {
        "auc_real": {"lo": 0.8475, "hi": 0.9514, "n_groups": 111, "n_boot": 2000},
        "mae_degraded": {"lo": 0.0735, "hi": 0.0921, "n_groups": 76, "n_boot": 2000},
    }
    write_model_card(tmp_path / "MODEL_CARD_heart.md", rep)
    card = (tmp_path / "MODEL_CARD_heart.md").read_text()
    row = next(line for line in card.splitlines() if line.startswith("| AUC good/poor, full recordings |"))
    assert f"{rep['model']['auc_real']:.4f} [0.751, 0.954]" in row
    assert f"{rep['group_cv']['pooled']['auc_real']:.4f} [0.848, 0.951]" in row
    mae = next(line for line in card.splitlines() if line.startswith("| MAE graded degradations |"))
    assert "0.0829 [0.0735, 0.0921]" in mae and "95 % patient-clustered bootstrap intervals" in card
    assert (
        "interval of `auc_real` is [0.751, 0.954] on the split (30 patients) and [0.848, 0.951] on the"
        " pooled CV (111 patients); 0.90 lies inside both" in card
    )
    # the nested CV's first fold assignment carries its own interval, before the mean over assignments
    from tests.test_estimators_nested import nested_stub

    nest = nested_stub(
        rep,
        "heart",
        8,
        pooled={"auc_real": 0.9123},
        pooled_intervals={"auc_real": {"lo": 0.85, "hi": 0.96, "n_groups": 111, "n_boot": 2000}},
        pooled_reliability=[],
        assignments=[{"fold_seed": 1}, {"fold_seed": 2}],
        repeated={"n": 2, "auc_real": {"mean": 0.8921, "std": 0.0202, "values": [0.9123, 0.8719]}},
    )
    (tmp_path / "nested_heart.json").write_text(json.dumps(nest))
    write_model_card(tmp_path / "MODEL_CARD_heart.md", rep)
    assert "| 0.9123 [0.850, 0.960] (0.8921 +- 0.0202) |" in (tmp_path / "MODEL_CARD_heart.md").read_text()
    (tmp_path / "nested_heart.json").unlink()
    # without intervals (an older report) the card is as before
    del rep["model_intervals"], rep["group_cv"]["pooled_intervals"]
    write_model_card(tmp_path / "old.md", rep)
    old = (tmp_path / "old.md").read_text()
    assert "Figures in brackets" not in old and "patient-bootstrap interval of `auc_real`" not in old
