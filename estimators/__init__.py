"""Heart and lung sound-quality estimators (Zhu, Smith, Hauser 2022, section "Sound Quality Estimator").

Run time: :func:`load_default` / :func:`load_model` give a :class:`QualityEstimator` whose
:meth:`~QualityEstimator.score` maps one mono recording to a :class:`QualityScore` in [0, 1].
Training (TPOT, imported lazily) lives in :mod:`auscultate.estimators.train`.
"""

from .audio import AudioError
from .core import ModelError, QualityEstimator, QualityScore, load_default, load_model, save_model

__all__ = [
    "AudioError",
    "ModelError",
    "QualityEstimator",
    "QualityScore",
    "load_default",
    "load_model",
    "save_model",
]
