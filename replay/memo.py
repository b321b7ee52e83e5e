"""Derivations a replay may reuse: registrations and quality scores, keyed by their inputs and code.

A replay re-runs the exam on the logged inputs. Two of its steps are pure functions of an input that
the log holds and of code that rarely changes: the registration of a scan (a few seconds each, most of
a replay) and the quality score of a recording (tens of milliseconds each). :class:`DerivationCache`
keeps what they returned, keyed by a SHA-256 over

* the input itself: every array's dtype, shape and bytes (the scan's points and normals, the
  recording's samples), and every other argument (side, seed, sample rate, the patient's sex and
  height);
* the code that computes it: the source of the component's module and of every ``auscultate`` module
  it imports, transitively, and every data file beside them (the reference bodies, the committed models);
* the versions of Python, NumPy, SciPy, Open3D, scikit-learn, noisereduce and joblib, and the machine
  architecture.

So a registration or a score is reused only where recomputing it would run the same code on the same
bytes with the same libraries; everything else in the replay (the state machine, every BO step, the
MAP of the prior, the motion plans, every comparison with the log) is re-derived every time. The first
replay of a log with a given version of the code derives everything, and a replay that changes a
registration or scoring setting through ``--set`` changes the input and derives again. What a cache
cannot catch is a result that depends on something outside that key (a changed compiled library
under the same version number, another CPU's rounding: it keys on the architecture, not the chip).

The directory holds one pickle per entry: use a directory of your own, as for any pickle.
"""

from __future__ import annotations

import ast
import hashlib
import os
import pickle
import platform
import sys
import tempfile
from collections.abc import Callable
from dataclasses import replace
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["DerivationCache", "code_digest"]

_PKG_ROOT = Path(__file__).resolve().parents[1]
"""The repository root: ``auscultate/<folder>`` are symlinks to its top-level folders."""
_LIBS = ("numpy", "scipy", "open3d", "sklearn", "noisereduce", "joblib")


def _module_file(name: str) -> Path | None:
    parts = name.split(".")
    if parts[0] != "auscultate":
        return None
    base = _PKG_ROOT.joinpath(*parts[1:]) if len(parts) > 1 else _PKG_ROOT / "auscultate"
    for cand in (base.with_suffix(".py"), base / "__init__.py"):
        if cand.is_file():
            return cand
    return None


def _imports(path: Path, module: str) -> set[str]:
    """The ``auscultate`` modules ``path`` (module ``module``) imports, at any depth of its code."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    pkg = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join([*base, node.module] if node.module else base)
            else:
                mod = node.module or ""
            out.add(mod)
            out.update(f"{mod}.{a.name}" for a in node.names)  # `from pkg import module`
    return {m for m in out if m.startswith("auscultate")}


@lru_cache(maxsize=8)
def code_digest(root_module: str) -> str:
    """SHA-256 over the source of ``root_module`` and every ``auscultate`` module it imports
    (transitively, by reading their ``import`` statements), every data file in their folders (not
    ``__pycache__``), and the library versions and architecture (module docstring)."""
    seen: dict[str, Path] = {}
    todo = [root_module]
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        f = _module_file(name)
        if f is None:
            continue
        seen[name] = f
        todo.extend(_imports(f, name))
    h = hashlib.sha256()
    files = {f.resolve() for f in seen.values()}
    for d in {f.parent for f in files}:
        for p in d.rglob("*"):
            if p.is_file() and "__pycache__" not in p.parts and p.suffix not in (".pyc", ".md"):
                files.add(p.resolve())
    for p in sorted(files):
        h.update(str(p.relative_to(_PKG_ROOT.resolve())).encode())
        h.update(hashlib.sha256(p.read_bytes()).digest())
    h.update(repr((sys.version_info[:3], platform.machine(), _versions())).encode())
    return h.hexdigest()


def _versions() -> tuple[str, ...]:
    from importlib.metadata import PackageNotFoundError, version

    out = []
    for lib in _LIBS:
        dist = {"sklearn": "scikit-learn"}.get(lib, lib)
        try:
            out.append(f"{lib}={version(dist)}")
        except PackageNotFoundError:
            out.append(f"{lib}=none")
    return tuple(out)


def _feed(h: Any, v: Any) -> None:
    if isinstance(v, np.ndarray):
        a = np.ascontiguousarray(v)
        h.update(f"nd:{a.dtype.str}:{a.shape}:".encode())
        h.update(a.tobytes())
    elif isinstance(v, list | tuple):
        h.update(f"seq:{len(v)}:".encode())
        for x in v:
            _feed(h, x)
    elif isinstance(v, dict):
        h.update(f"map:{len(v)}:".encode())
        for k in sorted(v):
            _feed(h, k)
            _feed(h, v[k])
    elif v is None or isinstance(v, bool | int | float | str | np.generic):
        h.update(f"{type(v).__name__}:{v!r};".encode())
    else:
        raise TypeError(f"cannot key a derivation on a {type(v).__name__}")


class DerivationCache:
    """Registrations and quality scores keyed by input, code and libraries (module docstring); in
    memory, and in ``directory`` when one is given (shared by later replays and other processes)."""

    def __init__(self, directory: Path | str | None = None) -> None:
        self.directory = Path(directory) if directory is not None else None
        if self.directory is not None:
            self.directory.mkdir(parents=True, exist_ok=True)
        self._mem: dict[str, Any] = {}
        self.hits = 0
        self.misses = 0

    def _key(self, kind: str, root_module: str, args: tuple[Any, ...], kwargs: dict[str, Any]) -> str:
        h = hashlib.sha256()
        h.update(f"{kind}:{code_digest(root_module)}:".encode())
        _feed(h, list(args))
        _feed(h, kwargs)
        return h.hexdigest()

    def _get(self, key: str) -> tuple[bool, Any]:
        if key in self._mem:
            return True, self._mem[key]
        if self.directory is not None:
            p = self.directory / key[:2] / f"{key}.pkl"
            try:
                with open(p, "rb") as f:
                    val = pickle.load(f)
            except (OSError, pickle.UnpicklingError, EOFError, AttributeError, ImportError):
                return False, None
            self._mem[key] = val
            return True, val
        return False, None

    def _put(self, key: str, val: Any) -> None:
        self._mem[key] = val
        if self.directory is None:
            return
        d = self.directory / key[:2]
        d.mkdir(exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=d, suffix=".tmp")  # written whole, then renamed: a concurrent
        try:  # replay (another worker) reads the old entry or the new one, never half of one
            with os.fdopen(fd, "wb") as f:
                pickle.dump(val, f, protocol=pickle.HIGHEST_PROTOCOL)
            os.replace(tmp, d / f"{key}.pkl")
        except OSError:
            Path(tmp).unlink(missing_ok=True)

    def memo(self, kind: str, root_module: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        """``fn`` reusing what it returned for the same arguments and the same ``root_module`` code."""

        def wrapped(*args: Any, **kwargs: Any) -> Any:
            key = self._key(kind, root_module, args, kwargs)
            hit, val = self._get(key)
            if hit:
                self.hits += 1
                return val
            self.misses += 1
            val = fn(*args, **kwargs)  # an exception is not kept: the next call raises it again
            self._put(key, val)
            return val

        return wrapped

    def components(self, comp: Any) -> Any:
        """``comp`` (:class:`auscultate.statemachine.exam.Components`) with its registration and its
        estimators' ``score`` reusing earlier derivations; the rest untouched."""
        register = self.memo("register", "auscultate.planning.registration", comp.register)
        ests = {k: _CachedEstimator(v, self.memo(f"score:{k}", "auscultate.estimators.core", v.score))
                for k, v in comp.estimators.items()}
        return replace(comp, register=register, estimators=ests)


class _CachedEstimator:
    """An estimator whose ``score`` goes through the cache; every other attribute is the estimator's."""

    def __init__(self, est: Any, score: Callable[..., Any]) -> None:
        self._est = est
        self.score = score

    def __getattr__(self, name: str) -> Any:
        return getattr(self._est, name)
