"""The run-time quality estimator: validate, pre-process, featurise, predict a 0-1 score.

A model file is a joblib dict ``{"format": "auscultate-quality/1", "structure", "feature_names",
"pipeline", "meta"}`` where ``pipeline`` is the fitted scikit-learn ``Pipeline`` that TPOT found
(``TPOTRegressor.fitted_pipeline_``). Loading it needs scikit-learn only, never TPOT.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import joblib
import numpy as np

from .audio import AudioError, preprocess, validate_audio
from .features import FEATURE_NAMES, clip_fraction, extract_features

__all__ = [
    "MODEL_FORMAT",
    "MIN_SECONDS",
    "ModelError",
    "QualityScore",
    "QualityEstimator",
    "featurize",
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

Structure = Literal["heart", "lung"]


class ModelError(ValueError):
    """A model file is missing, unreadable or of the wrong kind."""


@dataclass(frozen=True)
class QualityScore:
    """One recording's estimated quality in [0, 1], with flags for valid-but-useless input."""

    quality: float
    flags: tuple[str, ...] = ()
    features: dict[str, float] = field(default_factory=dict)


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
    flags: list[str] = []
    if x.size < MIN_SECONDS * sample_rate:
        flags.append("too_short")
    xc = x - float(np.mean(x))
    if float(np.sqrt(np.mean(xc * xc))) < SILENT_RMS:
        flags.append("silent")
    elif clip_fraction(x) >= CLIPPED_FRACTION:
        flags.append("clipped")
    if flags:
        return np.zeros(len(FEATURE_NAMES)), tuple(flags)
    raw, clean = preprocess(x, sample_rate, structure)
    return extract_features(raw, clean, structure, original=x), ()


class QualityEstimator:
    """Scores one structure's recordings with a fitted scikit-learn pipeline on :data:`FEATURE_NAMES`."""

    def __init__(self, structure: Structure, pipeline: Any, meta: dict[str, Any] | None = None) -> None:
        _check_structure(structure)
        if not hasattr(pipeline, "predict"):
            raise ModelError("pipeline has no predict(); pass a fitted scikit-learn estimator")
        self.structure: str = structure
        self.pipeline = pipeline
        self.meta: dict[str, Any] = dict(meta or {})

    def predict_features(self, feats: np.ndarray) -> np.ndarray:
        """Quality for rows of features, clipped to [0, 1].

        For a pipeline ending in a scikit-learn forest, the trees are evaluated in a plain loop
        (sum in tree order, then divide: what ``ForestRegressor.predict`` computes) to skip joblib's
        per-call overhead (~4 ms for 100 trees on one row); anything else calls ``predict``.
        """
        x = np.atleast_2d(np.asarray(feats, dtype=float))
        fast = self._fast_forest()
        if fast is None:
            y = np.asarray(self.pipeline.predict(x), dtype=float)
        else:
            pre, trees = fast
            xt = np.asarray(pre.transform(x) if pre is not None else x, dtype=np.float32)
            acc = np.zeros(xt.shape[0], dtype=np.float64)
            for t in trees:
                acc += t.predict(xt, check_input=False)
            y = acc / len(trees)
        return np.clip(y, 0.0, 1.0)

    def _fast_forest(self) -> tuple[Any, list[Any]] | None:
        if not hasattr(self, "_fast"):
            self._fast: tuple[Any, list[Any]] | None = None
            try:
                from sklearn.ensemble import ExtraTreesRegressor, RandomForestRegressor
                from sklearn.pipeline import Pipeline

                last = self.pipeline.steps[-1][1] if isinstance(self.pipeline, Pipeline) else self.pipeline
                if (
                    type(last) in (ExtraTreesRegressor, RandomForestRegressor)
                    and getattr(last, "n_outputs_", 1) == 1
                ):
                    pre = (
                        self.pipeline[:-1]
                        if isinstance(self.pipeline, Pipeline) and len(self.pipeline) > 1
                        else None
                    )
                    self._fast = (pre, list(last.estimators_))
            except (AttributeError, ImportError):
                self._fast = None
        return self._fast

    def score(self, audio: np.ndarray, sample_rate: int) -> QualityScore:
        """Score one mono recording (deterministic). Invalid input raises :class:`AudioError`."""
        feats, flags = featurize(audio, sample_rate, self.structure)  # type: ignore[arg-type]
        named = {n: float(v) for n, v in zip(FEATURE_NAMES, feats, strict=True)}
        if flags:
            return QualityScore(0.0, flags, named)
        q = float(self.predict_features(feats)[0])
        return QualityScore(q, (), named)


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
    return QualityEstimator(payload["structure"], payload["pipeline"], payload.get("meta"))


def load_default(structure: Structure) -> QualityEstimator:
    """Load the committed default model ``estimators/models/<structure>.joblib`` (no TPOT import)."""
    _check_structure(structure)
    return load_model(MODELS_DIR / f"{structure}.joblib")


__all__ += ["AudioError"]
