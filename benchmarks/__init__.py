"""The project's benchmarks, one module ``bench_<name>`` each, installed as ``auscultate.benchmarks``.

Each prints a table with ratios against a baseline measured in the same run. Run one with
``auscultate bench NAME`` or ``python -m auscultate.benchmarks.bench_NAME``.
"""

from __future__ import annotations

import importlib
import pkgutil
from types import ModuleType


def known() -> list[str]:
    """The names of the benchmarks (``bench_<name>`` modules of this package), sorted."""
    return sorted(m.name.removeprefix("bench_") for m in pkgutil.iter_modules(__path__) if m.name.startswith("bench_"))


def load(name: str) -> ModuleType:
    """The module ``auscultate.benchmarks.bench_<name>``; ``KeyError`` if there is none."""
    mod = name.replace("-", "_")
    if mod not in {n.replace("-", "_") for n in known()}:
        raise KeyError(name)
    return importlib.import_module(f"{__name__}.bench_{mod}")
