"""What a training or nested-CV report was made from: data hashes, package versions, settings.

:func:`data_hashes` and :func:`package_versions` are recorded in every report
(:mod:`auscultate.estimators.train`, :mod:`auscultate.estimators.nested`); :func:`matches` tells the model
card whether a nested report was made with the same settings as a training report.
"""

from __future__ import annotations

import importlib.metadata as md
import platform
from pathlib import Path
from typing import Any

from auscultate.logs.provenance import sha256_file

__all__ = ["PACKAGES", "SETTINGS", "data_hashes", "matches", "package_versions", "sha256_file"]

PACKAGES = ("numpy", "scipy", "scikit-learn", "noisereduce", "soundfile", "joblib", "tpot", "dask")
"""The packages whose versions a report records (besides Python's)."""

LABEL_FILES = (
    "SHA256SUMS",
    "MANIFEST.md",
    "heart/pascal_chsc2011/INCLUDED_files_with_labels.csv",
    "heart/circor_2022/DERIVED_quality_proxy.csv",
    "heart/circor_2022/training_data.csv",
)
"""Files of the data bundle hashed into a report: its checksum list (covers every file) and the label tables."""

SETTINGS = ("seed", "n_augment", "windows", "budget", "data_hashes")
"""Keys that must be equal in the nested report and the training report for the model card to show the
nested figures beside the training report's (:func:`matches`)."""


def data_hashes(data_root: Path) -> dict[str, str]:
    """sha256 of the bundle's SHA256SUMS (covers every file) and of each dataset's label tables, keyed by
    their path in the bundle; files the bundle lacks are left out."""
    root = Path(data_root)
    return {name: sha256_file(root / name) for name in LABEL_FILES if (root / name).is_file()}


def package_versions() -> dict[str, str]:
    """Python's version and those of :data:`PACKAGES` (``"absent"`` for one not installed)."""
    out = {"python": platform.python_version()}
    for p in PACKAGES:
        try:
            out[p] = md.version(p)
        except md.PackageNotFoundError:
            out[p] = "absent"
    return out


def matches(nested: dict[str, Any], report: dict[str, Any]) -> list[str]:
    """The :data:`SETTINGS` in which a nested report differs from a training report (empty: same).

    A budget without a ``selection`` entry was made before the rule could be chosen, by ``inner-cv``."""

    def norm(rep: dict[str, Any], key: str) -> Any:
        v = rep.get(key)
        return {"selection": "inner-cv", **v} if key == "budget" and isinstance(v, dict) else v

    return [k for k in SETTINGS if norm(nested, k) != norm(report, k)]
