"""Evaluation of a quality regressor on held-out (patient-split) samples.

Metrics (each returned in a plain dict so the model card and the CLI can print them):

* ``auc_real``: ROC AUC of the score against real good/poor labels (PASCAL; a labelled folder's
  ``quality >= 0.5``) on full-length held-out recordings; ``auc_crop4`` on their centre 4 s crops
  (recording length is a shortcut in PASCAL, crops remove it).
* ``auc_weak_circor``: AUC of the score against CirCor's weak label (murmur decided vs ``Unknown``);
  ``spearman_weak_segfrac``: Spearman correlation with CirCor's segmented fraction.
* ``mae_degraded``: MAE against ``q0 * (1 - level)`` on graded degradations of held-out recordings.
* ``spearman_sim``: Spearman correlation of the score with the simulator's true quality.
* ``reliability``: per score bin, the number of real labelled recordings, mean score and share
  labelled good (a calibration table: a score near 0.5 should mean about half good).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from scipy import stats
from sklearn.metrics import roc_auc_score

from .corpus import Sample

__all__ = ["CV_KEYS", "evaluate_predictions", "reliability_table", "sim_sweep_spearman"]

BINS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0001)


CV_KEYS: tuple[str, ...] = (
    "auc_real",
    "auc_crop4",
    "auc_real_scorable",
    "auc_real_normal",
    "auc_real_murmur",
    "mae_degraded",
    "auc_weak_circor",
    "spearman_sim_mixed",
    "mae_sim",
)
"""The metrics kept per fold of the patient-grouped CV (train) and tabulated in the model card."""


def _spearman(a: np.ndarray, b: Sequence[float] | np.ndarray) -> float | None:
    """Spearman rank correlation, or None when either side is constant (undefined)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if a.size < 3 or np.ptp(a) == 0 or np.ptp(b) == 0:
        return None
    return float(stats.spearmanr(a, b).statistic)


def _auc(y: Sequence[bool], s: np.ndarray) -> float | None:
    ya = np.asarray(y, dtype=bool)
    if ya.size < 2 or ya.all() or (~ya).all():
        return None
    return float(roc_auc_score(ya, s))


def reliability_table(good: Sequence[bool], score: np.ndarray) -> list[dict[str, float]]:
    """Rows ``{lo, hi, n, mean_score, frac_good}`` over the score bins :data:`BINS`."""
    g = np.asarray(good, dtype=float)
    rows = []
    for lo, hi in zip(BINS[:-1], BINS[1:], strict=True):
        sel = (score >= lo) & (score < hi)
        n = int(sel.sum())
        rows.append(
            {
                "lo": lo,
                "hi": min(hi, 1.0),
                "n": n,
                "mean_score": float(score[sel].mean()) if n else float("nan"),
                "frac_good": float(g[sel].mean()) if n else float("nan"),
            }
        )
    return rows


def evaluate_predictions(
    samples: Sequence[Sample], pred: np.ndarray, flagged: Sequence[bool] | np.ndarray | None = None
) -> dict[str, Any]:
    """All metrics for ``samples`` (already the held-out ones) and their predicted scores.

    ``flagged`` marks the samples the run-time code flags unusable (their ``pred`` is 0 by rule); without
    it ``auc_real_scorable`` equals ``auc_real``.
    """
    pred = np.asarray(pred, dtype=float)
    flag = np.zeros(len(samples), dtype=bool) if flagged is None else np.asarray(flagged, dtype=bool)
    if flag.shape != (len(samples),):
        raise ValueError(f"flagged has {flag.size} entries for {len(samples)} samples")
    kinds = np.array([s.kind for s in samples])
    good = [s.good for s in samples]
    out: dict[str, Any] = {"n": len(samples)}
    real = [i for i, s in enumerate(samples) if s.kind == "real" and s.good is not None]
    out["n_real"] = len(real)
    out["auc_real"] = _auc([bool(good[i]) for i in real], pred[real]) if real else None
    scorable = [i for i in real if not flag[i]]
    out["n_real_flagged"] = len(real) - len(scorable)
    out["auc_real_scorable"] = _auc([bool(good[i]) for i in scorable], pred[scorable]) if scorable else None
    crop = [i for i, s in enumerate(samples) if s.kind == "real_crop4" and s.good is not None]
    out["n_crop4"] = len(crop)
    out["auc_crop4"] = _auc([bool(good[i]) for i in crop], pred[crop]) if crop else None
    out["reliability"] = reliability_table([bool(good[i]) for i in real], pred[real]) if real else []
    # clean vs noisy within each of PASCAL's classes (details "normal", "murmur/noisymurmur", ...)
    for cls in ("normal", "murmur"):
        sub = [i for i in real if samples[i].detail.split("/")[0] == cls]
        out[f"auc_real_{cls}"] = _auc([bool(good[i]) for i in sub], pred[sub]) if sub else None
    if real:
        yr = np.array([samples[i].quality for i in real])
        out["mae_real"] = float(np.mean(np.abs(pred[real] - yr)))
    weak = [i for i, s in enumerate(samples) if s.kind == "weak" and s.good is not None]
    out["auc_weak_circor"] = _auc([bool(good[i]) for i in weak], pred[weak]) if weak else None
    seg = [i for i in weak if samples[i].weak is not None]
    out["spearman_weak_segfrac"] = (
        _spearman(pred[seg], [float(samples[i].weak or 0.0) for i in seg]) if len(seg) > 2 else None
    )
    deg = [int(i) for i in np.nonzero(kinds == "degraded")[0]]
    out["n_degraded"] = len(deg)
    if deg:
        y = np.array([samples[i].quality for i in deg])
        out["mae_degraded"] = float(np.mean(np.abs(pred[deg] - y)))
        per_kind: dict[str, list[float]] = {}
        for i in deg:
            k = samples[i].detail.split("@")[0]
            per_kind.setdefault(k, []).append(abs(pred[i] - samples[i].quality))
        out["mae_degraded_by_kind"] = {k: float(np.mean(v)) for k, v in sorted(per_kind.items())}
    sim = [int(i) for i in np.nonzero(kinds == "sim")[0]]
    if len(sim) > 2:
        y = np.array([samples[i].quality for i in sim])
        out["mae_sim"] = float(np.mean(np.abs(pred[sim] - y)))
        out["spearman_sim_mixed"] = _spearman(pred[sim], y)
    return out


def sim_sweep_spearman(
    score: Callable[[np.ndarray, int], float],
    structure: str,
    sim_module: Any,
    n: int = 21,
    seed: int = 123,
    sample_rate: int = 4000,
) -> dict[str, float | None]:
    """Spearman of ``score`` with the true quality over ``synthesize(quality=linspace(0, 1, n))`` at 7 N."""
    rng = np.random.default_rng(seed)
    qs = np.linspace(0.0, 1.0, n)
    scores = np.array(
        [score(sim_module.synthesize(structure, float(q), 10.0, sample_rate, rng), sample_rate) for q in qs]
    )
    return {
        "spearman_sim_sweep": _spearman(qs, scores),
        "mae_sim_sweep": float(np.mean(np.abs(scores - qs))),
    }
