"""Evaluation of a quality regressor on held-out (patient-split) samples.

Metrics (each returned in a plain dict so the model card and the CLI can print them):

* ``auc_real``: ROC AUC of the score against real good/poor labels (PASCAL; a labelled folder's
  ``quality >= 0.5``) on full-length held-out recordings; ``auc_crop4`` on their centre 4 s crops
  (recording length is a shortcut in PASCAL, crops remove it).
* ``auc_weak_circor``: AUC of the score against CirCor's weak label (murmur decided vs ``Unknown``);
  ``spearman_weak_segfrac``: Spearman correlation with CirCor's segmented fraction.
* ``mae_real``, ``spearman_real``: MAE and Spearman correlation against the real labels (PASCAL's are
  0.8/0.25; a clinic's labelled folder can rate recordings on the whole 0-1 scale, as the paper's
  clinicians did).
* ``mae_degraded``: MAE against ``q0 * (1 - level)`` on graded degradations of held-out recordings.
* ``spearman_sim``: Spearman correlation of the score with the simulator's true quality.
* ``reliability``: per score bin, the number of real labelled recordings, mean score and share
  labelled good (a calibration table: a score near 0.5 should mean about half good).

:func:`bootstrap_intervals` gives patient-clustered bootstrap intervals of the target metrics: with 44
real recordings in a split (168 in all), how far a figure could move with other patients matters as much
as the figure.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from scipy import stats
from sklearn.metrics import roc_auc_score

from .core import WindowRule
from .corpus import Sample

__all__ = [
    "CV_KEYS",
    "INTERVAL_KEYS",
    "REPEATED_KEYS",
    "bootstrap_intervals",
    "evaluate_predictions",
    "predict_scores",
    "reliability_table",
    "sim_sweep_spearman",
]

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

REPEATED_KEYS = CV_KEYS[: CV_KEYS.index("mae_degraded") + 1]
"""Pooled out-of-fold metrics reported over several fold assignments (``group_cv["repeated"]``): the
real-label AUCs and the degradation MAE, the leading part of :data:`CV_KEYS`."""


def predict_scores(
    pipe: Any,
    X: np.ndarray,
    flagged: np.ndarray,
    windows: Sequence[np.ndarray | None] | None = None,
    rule: WindowRule | None = None,
) -> np.ndarray:
    """Scores of feature rows ``X`` by a fitted ``pipe``, clipped to [0, 1], flagged rows 0; with a window
    ``rule``, each row's score is the rule's quantile of its ``windows`` rows' scores, as
    :meth:`auscultate.estimators.core.QualityEstimator.score` computes it."""
    if rule is None or windows is None:
        p = np.clip(np.asarray(pipe.predict(X), dtype=float), 0.0, 1.0)
    else:
        rows = [np.asarray(w) for w in windows]
        allp = np.clip(np.asarray(pipe.predict(np.vstack(rows)), dtype=float), 0.0, 1.0)
        ends = np.cumsum([r.shape[0] for r in rows])
        p = np.array([rule.aggregate(part) for part in np.split(allp, ends[:-1])])
    p[flagged] = 0.0
    return p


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


def _rank_auc(y: np.ndarray, s: np.ndarray) -> float | None:
    """ROC AUC as the Mann-Whitney statistic (ties count half): ``roc_auc_score``'s value, ~20x faster
    for the many small draws of :func:`bootstrap_intervals`; None with one class only."""
    n_pos = int(y.sum())
    n_neg = y.size - n_pos
    if n_pos == 0 or n_neg == 0:
        return None
    ranks = stats.rankdata(s)
    return float((ranks[y].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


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
        out["spearman_real"] = _spearman(pred[real], yr) if len(real) > 2 else None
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


INTERVAL_KEYS: tuple[str, ...] = ("auc_real", "auc_crop4", "mae_degraded")
"""The target metrics that :func:`bootstrap_intervals` gives intervals for by default (where they apply);
it also knows ``mae_real`` and ``spearman_real``, for a clinic's rated recordings."""

MIN_INTERVAL_GROUPS = 5
"""Fewer patients than this give no interval: resampling 1-4 clusters says nothing about other patients."""

_INTERVAL_ROWS: dict[str, Callable[[Sample], bool]] = {
    "auc_real": lambda s: s.kind == "real" and s.good is not None,
    "auc_crop4": lambda s: s.kind == "real_crop4" and s.good is not None,
    "mae_degraded": lambda s: s.kind == "degraded",
    "mae_real": lambda s: s.kind == "real" and s.good is not None,
    "spearman_real": lambda s: s.kind == "real" and s.good is not None,
}


def bootstrap_intervals(
    samples: Sequence[Sample],
    pred: np.ndarray,
    keys: Sequence[str] = INTERVAL_KEYS,
    n_boot: int = 2000,
    seed: int = 0,
    level: float = 0.95,
) -> dict[str, dict[str, float]]:
    """Patient-clustered percentile bootstrap intervals of ``keys`` (metrics of :func:`evaluate_predictions`).

    For each metric, the patients (``Sample.group``) with rows of that metric are drawn with replacement,
    as many as there are, each bringing all its rows (a patient's recordings are not independent, so
    resampling rows would make the interval too narrow); the metric is recomputed on each of ``n_boot``
    draws and the interval is the central ``level`` share of the values. ``pred`` is scored as given
    (flagged recordings at 0, as :func:`evaluate_predictions` takes them). Returns ``{key: {"lo", "hi",
    "n_groups", "n_boot"}}`` for the keys that apply and have at least :data:`MIN_INTERVAL_GROUPS`
    patients; draws where an AUC is undefined (one class only) are skipped. Seeded: the same inputs give
    the same intervals.
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    pred = np.asarray(pred, dtype=float)
    if pred.shape != (len(samples),):
        raise ValueError(f"pred has {pred.size} entries for {len(samples)} samples")
    good = np.array([bool(s.good) for s in samples])
    target = np.array([s.quality for s in samples])

    def metric(key: str, idx: np.ndarray) -> float | None:
        if key.startswith("auc"):
            return _rank_auc(good[idx], pred[idx])
        if key.startswith("spearman"):
            return _spearman(pred[idx], target[idx])
        return float(np.mean(np.abs(pred[idx] - target[idx])))

    out: dict[str, dict[str, float]] = {}
    for key in keys:
        if key not in _INTERVAL_ROWS:
            raise ValueError(f"no interval for {key!r}; choose from {', '.join(_INTERVAL_ROWS)}")
        rows = [i for i, s in enumerate(samples) if _INTERVAL_ROWS[key](s)]
        by_group: dict[str, list[int]] = {}
        for i in rows:
            by_group.setdefault(samples[i].group, []).append(i)
        if len(by_group) < MIN_INTERVAL_GROUPS:
            continue
        members = [np.array(v) for _, v in sorted(by_group.items())]
        rng = np.random.default_rng([seed, list(_INTERVAL_ROWS).index(key)])
        vals = []
        for draw in rng.integers(0, len(members), size=(n_boot, len(members))):
            v = metric(key, np.concatenate([members[g] for g in draw]))
            if v is not None:
                vals.append(v)
        if len(vals) < n_boot // 2:
            continue
        lo, hi = np.quantile(vals, [(1.0 - level) / 2.0, (1.0 + level) / 2.0])
        out[key] = {"lo": float(lo), "hi": float(hi), "n_groups": len(members), "n_boot": len(vals)}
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
