"""The run-time quality estimator: validate, pre-process, featurise, predict a 0-1 score.

A model file is a joblib dict ``{"format": "auscultate-quality/1", "structure", "feature_names",
"pipeline", "meta"}`` where ``pipeline`` is the fitted scikit-learn ``Pipeline`` that TPOT found
(``TPOTRegressor.fitted_pipeline_``). Loading it needs scikit-learn only, never TPOT.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import joblib
import numpy as np

from auscultate.logs.vocabulary import Structure

from .audio import WORKING_RATE, AudioError, preprocess, validate_audio
from .features import FEATURE_NAMES, clip_fraction, extract_features

__all__ = [
    "MODEL_FORMAT",
    "MIN_SECONDS",
    "ModelError",
    "QualityScore",
    "QualityEstimator",
    "featurize",
    "featurize_windows",
    "WindowRule",
    "load_default",
    "load_model",
    "save_model",
    "MODELS_DIR",
]

MODEL_FORMAT = "auscultate-quality/1"
MODELS_DIR = Path(__file__).resolve().parent / "models"
MIN_SECONDS = 1.0
"""Shorter recordings get quality 0 with flag ``too_short`` (about one heart cycle or less)."""
SILENT_RMS = 1e-4
"""Recordings with RMS under this (full scale = 1) get quality 0 with flag ``silent``."""
CLIPPED_FRACTION = 0.25
"""Recordings with at least this share of samples on the rail get quality 0 with flag ``clipped``."""



class ModelError(ValueError):
    """A model file is missing, unreadable or of the wrong kind."""


@dataclass(frozen=True)
class QualityScore:
    """One recording's estimated quality in [0, 1], with flags for valid-but-useless input."""

    quality: float
    flags: tuple[str, ...] = ()
    features: dict[str, float] = field(default_factory=dict)
    windows: tuple[float, ...] = ()
    """Each window's score, in time order, when the model scored the recording by windows
    (:class:`WindowRule`); empty when it scored it whole (no rule, or no longer than one window)."""


def _check_structure(structure: str) -> None:
    if structure not in ("heart", "lung"):
        raise ValueError(f"structure must be 'heart' or 'lung', got {structure!r}")


def featurize(
    audio: np.ndarray, sample_rate: int, structure: Structure
) -> tuple[np.ndarray, tuple[str, ...]]:
    """Validate ``audio`` and return ``(feature vector, flags)``; flags non-empty means unusable.

    Flags: ``too_short`` (< 1 s), ``silent`` (RMS < 1e-4 of full scale), ``clipped`` (>= 25 % of samples
    at the rail). Raises :class:`AudioError` for invalid input.
    """
    _check_structure(structure)
    x = validate_audio(audio, sample_rate)
    flags = _flags(x, sample_rate)
    if flags:
        return np.zeros(len(FEATURE_NAMES)), flags
    raw, clean = preprocess(x, sample_rate, structure)
    return extract_features(raw, clean, structure, original=x), ()


def _flags(x: np.ndarray, sample_rate: int) -> tuple[str, ...]:
    """The flags of a validated recording (see :func:`featurize`)."""
    flags: list[str] = []
    if x.size < MIN_SECONDS * sample_rate:
        flags.append("too_short")
    xc = x - float(np.mean(x))
    if float(np.sqrt(np.mean(xc * xc))) < SILENT_RMS:
        flags.append("silent")
    elif clip_fraction(x) >= CLIPPED_FRACTION:
        flags.append("clipped")
    return tuple(flags)


@dataclass(frozen=True)
class WindowRule:
    """Score a recording by its windows: the ``quantile`` of the window scores.

    Windows are ``seconds`` long, start every ``hop`` seconds, and the last one ends at the recording's
    end; a recording no longer than one window is scored whole. Noise in a recording comes and goes
    (a cry, a bumped chest piece, a few seconds of rub), and a clinician calls a recording noisy when
    part of it is: a low quantile of its parts says that, where one feature vector of the whole
    recording averages the noisy part away. On the heart corpus the lower quartile of 3 s windows
    raised the pooled patient-grouped CV AUC against PASCAL's labels from 0.890 to 0.905 (mean of 5 fold
    assignments), with the same fitted model (``models/STUDIES_heart.md``).
    """

    seconds: float = 3.0
    hop: float = 3.0
    quantile: float = 0.25

    def __post_init__(self) -> None:
        if not (
            self.seconds >= MIN_SECONDS and 0.0 < self.hop <= self.seconds and 0.0 <= self.quantile <= 1.0
        ):
            raise ValueError(
                f"window rule needs seconds >= {MIN_SECONDS}, 0 < hop <= seconds and 0 <= quantile <= 1;"
                f" got seconds={self.seconds}, hop={self.hop}, quantile={self.quantile}"
            )

    def as_dict(self) -> dict[str, float]:
        return {"seconds": self.seconds, "hop": self.hop, "quantile": self.quantile}

    @staticmethod
    def from_meta(meta: dict[str, Any] | None) -> WindowRule | None:
        w = (meta or {}).get("windows")
        return None if not w else WindowRule(float(w["seconds"]), float(w["hop"]), float(w["quantile"]))

    def aggregate(self, scores: np.ndarray) -> float:
        return float(np.quantile(np.asarray(scores, dtype=float), self.quantile))


def window_starts(n: int, rate: int, rule: WindowRule) -> list[int]:
    """Start samples of ``rule``'s windows over ``n`` samples at ``rate`` (``[0]`` when it fits one)."""
    w, h = int(round(rule.seconds * rate)), max(1, int(round(rule.hop * rate)))
    if n <= w:
        return [0]
    starts = list(range(0, n - w + 1, h))
    if starts[-1] != n - w:
        starts.append(n - w)
    return starts


def featurize_windows(
    audio: np.ndarray, sample_rate: int, structure: Structure, rule: WindowRule
) -> tuple[np.ndarray, tuple[str, ...]]:
    """Validate ``audio`` and return ``(one feature row per window, flags)``, as :func:`featurize` does
    for the whole recording (flags are the whole recording's; a flagged recording gives one zero row).

    The recording is pre-processed once (resampling, spectral gating over the whole recording, band-pass)
    and each window's features are computed on its slice, rescaled to unit RMS as :func:`featurize`
    scales a whole recording; a recording no longer than one window gives :func:`featurize`'s row.
    """
    _check_structure(structure)
    x = validate_audio(audio, sample_rate)
    flags = _flags(x, sample_rate)
    if flags:
        return np.zeros((1, len(FEATURE_NAMES))), flags
    raw, clean = preprocess(x, sample_rate, structure)
    starts = window_starts(x.size, sample_rate, rule)
    if len(starts) == 1:
        return extract_features(raw, clean, structure, original=x)[None, :], ()
    w = int(round(rule.seconds * sample_rate))
    ratio = WORKING_RATE / sample_rate
    rows = []
    for a in starts:
        lo, hi = int(round(a * ratio)), min(raw.size, int(round((a + w) * ratio)))
        r, c = raw[lo:hi], clean[lo:hi]
        rms = float(np.sqrt(np.mean(r * r)))
        if rms > 0:
            r, c = r / rms, c / rms
        rows.append(extract_features(r, c, structure, original=x[a : a + w]))
    return np.array(rows), ()


class QualityEstimator:
    """Scores one structure's recordings with a fitted scikit-learn pipeline on :data:`FEATURE_NAMES`."""

    def __init__(self, structure: Structure, pipeline: Any, meta: dict[str, Any] | None = None) -> None:
        _check_structure(structure)
        if not hasattr(pipeline, "predict"):
            raise ModelError("pipeline has no predict(); pass a fitted scikit-learn estimator")
        self.structure: str = structure
        self.pipeline = pipeline
        self.meta: dict[str, Any] = dict(meta or {})
        self.windows: WindowRule | None = WindowRule.from_meta(self.meta)
        #: the model file it was loaded from, ``<name>@sha256:<hex>`` (``load_model``); "" when built in memory
        self.model_id: str = ""

    def predict_features(self, feats: np.ndarray) -> np.ndarray:
        """Quality for rows of features, clipped to [0, 1].

        Same values as ``pipeline.predict``, computed by :func:`_predict_fast`: a scikit-learn forest's
        trees are evaluated in a plain loop (sum in tree order, then divide: what
        ``ForestRegressor.predict`` computes) on each tree's ``tree_`` directly, skipping joblib's
        per-call overhead (~4 ms for 100 trees on one row) and each tree's input checks (~30 us a tree),
        and an unweighted ``VotingRegressor`` averages its members computed the same way.
        """
        x = np.atleast_2d(np.asarray(feats, dtype=float))
        return np.clip(_predict_fast(self.pipeline, x), 0.0, 1.0)

    def score(self, audio: np.ndarray, sample_rate: int) -> QualityScore:
        """Score one mono recording (deterministic). Invalid input raises :class:`AudioError`.

        With a window rule (``meta["windows"]``) the score is the rule's quantile of the window scores,
        and ``features`` holds the median of each feature over the windows.
        """
        if self.windows is None:
            feats, flags = featurize(audio, sample_rate, self.structure)  # type: ignore[arg-type]
            named = {n: float(v) for n, v in zip(FEATURE_NAMES, feats, strict=True)}
            if flags:
                return QualityScore(0.0, flags, named)
            q = float(self.predict_features(feats)[0])
            return QualityScore(q, (), named)
        rows, flags = featurize_windows(audio, sample_rate, self.structure, self.windows)  # type: ignore[arg-type]
        named = {n: float(v) for n, v in zip(FEATURE_NAMES, np.median(rows, axis=0), strict=True)}
        if flags:
            return QualityScore(0.0, flags, named)
        ws = self.predict_features(rows)
        if ws.size == 1:  # no longer than one window: scored whole
            return QualityScore(float(ws[0]), (), named)
        return QualityScore(self.windows.aggregate(ws), (), named, tuple(float(v) for v in ws))

    def predict_windows(self, rows: np.ndarray) -> float:
        """The score of one recording from its window feature rows (whole-recording row without a rule)."""
        ws = self.predict_features(rows)
        return float(ws[0]) if self.windows is None else self.windows.aggregate(ws)


def _predict_fast(model: Any, x: np.ndarray) -> np.ndarray:
    """``model.predict(x)`` for pipelines, unweighted voting ensembles and forests, without joblib."""
    from sklearn.ensemble import ExtraTreesRegressor, RandomForestRegressor, VotingRegressor
    from sklearn.pipeline import Pipeline

    if isinstance(model, Pipeline):
        for _, step in model.steps[:-1]:
            x = _transform_fast(step, x) if FAST_PATHS else step.transform(x)
        return _predict_fast(model.steps[-1][1], x)
    if isinstance(model, VotingRegressor) and model.weights is None:
        return np.mean([_predict_fast(m, x) for m in model.estimators_], axis=0)
    if type(model) in (ExtraTreesRegressor, RandomForestRegressor) and getattr(model, "n_outputs_", 1) == 1:
        xt = np.ascontiguousarray(x, dtype=np.float32)
        flat = _flat_trees(model) if FAST_PATHS else None
        if flat is not None and xt.ndim == 2 and xt.shape[1] == model.n_features_in_ and np.isfinite(xt).all():
            return flat.sum_in_order(xt.astype(np.float64), 0.0) / len(model.estimators_)
        acc = np.zeros(xt.shape[0], dtype=np.float64)
        for t in model.estimators_:  # DecisionTreeRegressor.predict, one output: tree_.predict(X)[:, 0]
            acc += t.tree_.predict(xt)[:, 0]
        return acc / len(model.estimators_)
    if _is_plain_knn(model):
        return _knn_predict(model, x)
    if FAST_PATHS and _is_plain_hgb(model) and SCORING_OPENMP_THREADS is not None:
        xx = np.asarray(x, dtype=np.float64)
        flat = _flat_trees(model)
        if flat is not None and xx.ndim == 2 and xx.shape[1] == model.n_features_in_ and np.isfinite(xx).all():
            raw = flat.sum_in_order(xx, np.zeros((xx.shape[0], 1)) + model._baseline_prediction)
            return np.asarray(model._loss.link.inverse(raw), dtype=float)
        return _hgb_predict(model, x, SCORING_OPENMP_THREADS)
    if type(model).__name__ == "HistGradientBoostingRegressor":
        # one OpenMP thread: its predictor opens a parallel region per boosting iteration, and on a
        # loaded machine each region waits for a busy core (10 s heart score with 2 busy processes on
        # 2 cores: 888 ms median with OpenMP's threads, 42 ms with one; benchmarks/bench_estimators)
        with _openmp_controller().limit(limits=SCORING_OPENMP_THREADS, user_api="openmp"):
            return np.asarray(model.predict(x), dtype=float)
    return np.asarray(model.predict(x), dtype=float)


FAST_PATHS = True
"""False only inside :func:`reference_path`: predictions as before issue 28's rewrites (each scaler's own
``transform``, each tree's compiled ``predict``, HistGradientBoosting's ``predict`` under a thread limit)."""


@contextmanager
def reference_path() -> Iterator[None]:
    """Score by the code path before issue 28's fast paths, for the benchmark's baseline and the exactness
    tests: noisereduce's own spectral gate (:func:`~auscultate.estimators.audio.denoise_reference`),
    ``scipy.signal.sosfilt`` and ``scipy.signal.hilbert`` themselves, numpy's ``quantile``/``percentile``/
    ``median`` and the predictions of :data:`FAST_PATHS` ``= False``. Not kept: two savings that skip
    unused work (prominences of autocorrelation peaks that are no feature, one recomputed frame-energy
    array). It swaps module attributes: not for concurrent scoring."""
    global FAST_PATHS
    from . import audio, features

    saved = (audio.denoise, audio._SOSFILT, features._Sorted, features._hilbert, FAST_PATHS)
    audio.denoise = audio.denoise_reference
    audio._SOSFILT = None
    features._Sorted = features._NumpyQuantiles
    features._hilbert = features._scipy_hilbert
    FAST_PATHS = False
    try:
        yield
    finally:
        audio.denoise, audio._SOSFILT, features._Sorted, features._hilbert, FAST_PATHS = saved


SCORING_OPENMP_THREADS: int | None = 1
"""OpenMP threads for HistGradientBoosting while scoring (None: OpenMP's default, for the benchmark's
comparison row only)."""
_OPENMP: list[Any] = []


def _openmp_controller() -> Any:
    """A ``threadpoolctl.ThreadpoolController``, made once (it inspects the loaded libraries)."""
    if not _OPENMP:
        from threadpoolctl import ThreadpoolController

        _OPENMP.append(ThreadpoolController())
    return _OPENMP[0]


def _plain_output(step: Any) -> bool:
    """``step.transform`` returns a plain array (no pandas/polars output configured)."""
    from sklearn import get_config

    own = getattr(step, "_sklearn_output_config", {}).get("transform")
    return own in (None, "default") and (own == "default" or get_config()["transform_output"] == "default")


def _transform_fast(step: Any, x: np.ndarray) -> np.ndarray:
    """``step.transform(x)`` for a float64 2-D ``x``; ``StandardScaler``, ``MaxAbsScaler`` and
    ``MinMaxScaler`` (with ``copy=True``) by their own arithmetic on a copy (``X -= mean_; X /= scale_``,
    ``X /= scale_``, ``X *= scale_; X += min_``, and the optional clips), without the input checks
    (~0.1 ms a call); anything else by its ``transform``."""
    from sklearn.preprocessing import MaxAbsScaler, MinMaxScaler, StandardScaler

    plain = x.dtype == np.float64 and x.ndim == 2 and _plain_output(step)
    if not plain or getattr(step, "copy", None) is not True:  # copy=False scales the caller's array in place
        return np.asarray(step.transform(x))
    if type(step) is StandardScaler and x.shape[1] == step.n_features_in_:
        out = np.array(x, dtype=np.float64, copy=True)
        if step.with_mean:
            out -= step.mean_
        if step.with_std:
            out /= step.scale_
        return out
    if type(step) is MaxAbsScaler and x.shape[1] == step.n_features_in_:
        out = np.array(x, dtype=np.float64, copy=True)
        out /= step.scale_
        if getattr(step, "clip", False):
            np.clip(out, -1.0, 1.0, out=out)
        return out
    if type(step) is MinMaxScaler and x.shape[1] == step.n_features_in_:
        out = np.array(x, dtype=np.float64, copy=True)
        out *= step.scale_
        out += step.min_
        if step.clip:
            np.clip(out, step.feature_range[0], step.feature_range[1], out=out)
        return out
    return np.asarray(step.transform(x))


_Tree = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


class _FlatTrees:
    """The trees of a fitted forest or HistGradientBoosting model as flat node arrays, walked for all trees
    and rows at once: a node sends a row left when ``x[feature] <= threshold`` (what scikit-learn's
    compiled tree walks test for a finite value; leaves point at themselves), and the leaf values are
    added tree after tree, in the models' order, onto ``start`` (a sequential sum, as the forests' and
    HistGradientBoosting's own loops add them). Only for finite inputs and numeric (non-categorical)
    splits; ``tests/test_estimators_train.py`` checks it against ``predict``."""

    def __init__(
        self,
        feature: np.ndarray,
        threshold: np.ndarray,
        left: np.ndarray,
        right: np.ndarray,
        value: np.ndarray,
        roots: np.ndarray,
        depth: int,
    ) -> None:
        self.feature, self.threshold, self.left, self.right = feature, threshold, left, right
        self.value, self.roots, self.depth = value, roots, depth

    @staticmethod
    def build(trees: list[_Tree]) -> _FlatTrees:
        """``trees``: per tree ``(feature, threshold, left, right, value, is_leaf)`` with local indices."""
        feats, thrs, lefts, rights, vals, roots = [], [], [], [], [], []
        off = 0
        for feature, threshold, left, right, value, is_leaf in trees:
            own = np.arange(feature.size, dtype=np.intp) + off
            feats.append(np.where(is_leaf, 0, feature).astype(np.intp))
            thrs.append(np.asarray(threshold, dtype=np.float64))
            lefts.append(np.where(is_leaf, own, np.asarray(left, dtype=np.intp) + off))
            rights.append(np.where(is_leaf, own, np.asarray(right, dtype=np.intp) + off))
            vals.append(np.asarray(value, dtype=np.float64))
            roots.append(off)
            off += feature.size
        flat = _FlatTrees(
            np.concatenate(feats), np.concatenate(thrs), np.concatenate(lefts), np.concatenate(rights),
            np.concatenate(vals), np.asarray(roots, dtype=np.intp), 0,
        )
        flat.depth = flat._max_depth()
        return flat

    def _max_depth(self) -> int:
        node = self.roots.copy()
        d = 0
        while True:  # every path ends at a leaf, which points at itself
            nxt = np.unique(np.concatenate((self.left[node], self.right[node])))
            if np.array_equal(nxt, node):
                return d
            node, d = nxt, d + 1

    def leaves(self, x: np.ndarray) -> np.ndarray:
        """Leaf index per (tree, row) for float64 rows ``x``."""
        rows = np.arange(x.shape[0])[None, :]
        node = np.repeat(self.roots[:, None], x.shape[0], axis=1)
        for _ in range(self.depth):
            go_left = x[rows, self.feature[node]] <= self.threshold[node]
            node = np.where(go_left, self.left[node], self.right[node])
        return node

    def sum_in_order(self, x: np.ndarray, start: Any) -> np.ndarray:
        """``start`` plus every tree's leaf value, added one tree after another (shape ``(rows,)``)."""
        v = self.value[self.leaves(x)]
        base = np.broadcast_to(np.asarray(start, dtype=np.float64).reshape(-1), (x.shape[0],))
        return np.asarray(np.cumsum(np.vstack((base[None, :], v)), axis=0)[-1])


_FLAT: dict[int, tuple[Any, _FlatTrees | None]] = {}


def _flat_trees(model: Any) -> _FlatTrees | None:
    """The model's :class:`_FlatTrees`, made once per model; None where a tree has splits it cannot walk."""
    got = _FLAT.get(id(model))
    if got is not None and got[0] is model:
        return got[1]
    trees: list[_Tree] = []
    if hasattr(model, "_predictors"):  # HistGradientBoosting, one tree per iteration
        for (pred,) in model._predictors:
            nd = pred.nodes
            if nd["is_categorical"].any():
                trees = []
                break
            leaf = nd["is_leaf"].astype(bool)
            trees.append((nd["feature_idx"], nd["num_threshold"], nd["left"], nd["right"], nd["value"], leaf))
    else:  # forest of DecisionTreeRegressor, one output
        for est in model.estimators_:
            t = est.tree_
            leaf = t.children_left == -1
            trees.append((t.feature, t.threshold, t.children_left, t.children_right, t.value[:, 0, 0], leaf))
    flat = _FlatTrees.build(trees) if trees else None
    if len(_FLAT) > 32:
        _FLAT.clear()
    _FLAT[id(model)] = (model, flat)
    return flat


def _is_plain_hgb(model: Any) -> bool:
    from sklearn.ensemble import HistGradientBoostingRegressor

    return (
        type(model) is HistGradientBoostingRegressor
        and getattr(model, "_preprocessor", None) is None
        and getattr(model, "n_trees_per_iteration_", 0) == 1
    )


def _hgb_predict(model: Any, x: np.ndarray, n_threads: int) -> np.ndarray:
    """``HistGradientBoostingRegressor.predict(x)`` as its ``_raw_predict`` computes it: the baseline, then
    each iteration's tree added in order (the same compiled ``_predict_from_raw_data`` on ``n_threads``
    OpenMP threads), then the loss's inverse link; without its input checks and without a
    ``threadpoolctl`` limit per call (the thread count goes to the kernel directly)."""
    from sklearn.ensemble._hist_gradient_boosting._predictor import _predict_from_raw_data

    xx = np.asarray(x, dtype=np.float64)
    if xx.ndim != 2 or xx.shape[1] != model.n_features_in_:
        return np.asarray(model.predict(x), dtype=float)
    known_cat_bitsets, f_idx_map = model._bin_mapper.make_known_categories_bitsets()
    n = xx.shape[0]
    raw = np.zeros((n, 1), dtype=model._baseline_prediction.dtype, order="F")
    raw += model._baseline_prediction
    out = np.empty(n, dtype=np.float64)
    for (pred,) in model._predictors:
        _predict_from_raw_data(
            pred.nodes, xx, pred.raw_left_cat_bitsets, known_cat_bitsets, f_idx_map, n_threads, out
        )
        raw[:, 0] += out
    return np.asarray(model._loss.link.inverse(raw.ravel()), dtype=float)


def _is_plain_knn(model: Any) -> bool:
    from sklearn.neighbors import KNeighborsRegressor

    return (
        type(model) is KNeighborsRegressor
        and getattr(model, "effective_metric_", None) in ("manhattan", "euclidean")
        and model.weights in ("uniform", "distance")
        and np.ndim(getattr(model, "_y", np.zeros((0, 0)))) == 1
    )


def _knn_predict(model: Any, x: np.ndarray) -> np.ndarray:
    """``KNeighborsRegressor.predict`` by brute force (scipy ``cdist``), skipping its per-call set-up
    (~5 ms on one row): the ``n_neighbors`` nearest training rows, mean of their targets, or weighted by
    ``1 / distance`` (rows at distance 0 alone when there are any), as scikit-learn does."""
    from scipy.spatial.distance import cdist

    fit_x = model._fit_X
    d = cdist(x, fit_x, "cityblock" if model.effective_metric_ == "manhattan" else "euclidean")
    k = min(int(model.n_neighbors), fit_x.shape[0])
    ind = np.argsort(d, axis=1, kind="stable")[:, :k]
    dk = np.take_along_axis(d, ind, axis=1)
    yk = np.asarray(model._y, dtype=float)[ind]
    if model.weights == "uniform":
        return np.asarray(yk.mean(axis=1))
    with np.errstate(divide="ignore"):
        w = 1.0 / dk
    zero = dk == 0.0
    exact = zero.any(axis=1)
    w[exact] = zero[exact].astype(float)
    return np.asarray((yk * w).sum(axis=1) / w.sum(axis=1))


def save_model(path: Path, estimator: QualityEstimator) -> None:
    """Write ``estimator`` as a joblib model file (compressed)."""
    payload = {
        "format": MODEL_FORMAT,
        "structure": estimator.structure,
        "feature_names": list(FEATURE_NAMES),
        "pipeline": estimator.pipeline,
        "meta": estimator.meta,
    }
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    joblib.dump(payload, path, compress=3)


def load_model(path: Path) -> QualityEstimator:
    """Load a model file written by :func:`save_model`; raise :class:`ModelError` when it is not one."""
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"model file {path} does not exist; train one with `auscultate estimators train`")
    try:
        payload = joblib.load(path)
    except Exception as exc:  # joblib/pickle raise many types
        raise ModelError(f"cannot load model {path}: {exc}") from exc
    if not isinstance(payload, dict) or payload.get("format") != MODEL_FORMAT:
        raise ModelError(f"{path} is not an auscultate quality model (format {MODEL_FORMAT})")
    if list(payload.get("feature_names", [])) != list(FEATURE_NAMES):
        raise ModelError(f"{path} was trained on other features; retrain it with this version")
    est = QualityEstimator(payload["structure"], payload["pipeline"], payload.get("meta"))
    est.model_id = f"{path.name}@sha256:{hashlib.sha256(path.read_bytes()).hexdigest()}"
    return est


def load_default(structure: Structure) -> QualityEstimator:
    """Load the committed default model ``estimators/models/<structure>.joblib`` (no TPOT import)."""
    _check_structure(structure)
    return load_model(MODELS_DIR / f"{structure}.joblib")


__all__ += ["AudioError"]
