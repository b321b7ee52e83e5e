"""Load a benchmark script from ``benchmarks/`` by path.

By path, not by import: another installed distribution (dash, pulled in by TPOT) ships a top-level
package also called ``benchmarks``, which would shadow ours depending on the current folder.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

ROOT = Path(__file__).resolve().parents[1]
BENCH_DIR = ROOT / "benchmarks"


def known() -> list[str]:
    return sorted(p.stem.removeprefix("bench_") for p in BENCH_DIR.glob("bench_*.py"))


def load(name: str) -> ModuleType:
    """The module ``benchmarks/bench_<name>.py`` (loaded once); ``KeyError`` if there is none."""
    path = BENCH_DIR / f"bench_{name.replace('-', '_')}.py"
    if not path.exists():
        raise KeyError(name)
    mod_name = f"_auscultate_bench_{path.stem}"
    if mod_name in sys.modules:
        return sys.modules[mod_name]
    if str(ROOT) not in sys.path:  # benchmarks import the project's packages (and tests' fakes)
        sys.path.insert(0, str(ROOT))
    spec = importlib.util.spec_from_file_location(mod_name, path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[mod_name] = mod
    spec.loader.exec_module(mod)
    return mod
