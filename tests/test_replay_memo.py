"""Replay's derivation cache (issue 28): a cached replay finds what a full one finds, and a cached
derivation is reused only for the same input and the same code."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import auscultate.replay.memo as memo
from auscultate.replay.memo import DerivationCache, code_digest
from auscultate.replay.replayer import replay_log

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "heart-bo-s1" / "session.mcap"


def test_code_digest_covers_the_imported_modules(tmp_path: Path) -> None:
    seen: set[str] = set()
    real = memo._module_file

    def spy(name: str) -> Path | None:
        f = real(name)
        if f is not None:
            seen.add(name)
        return f

    code_digest.cache_clear()
    try:
        memo._module_file = spy  # type: ignore[assignment]
        code_digest("auscultate.planning.registration")
    finally:
        memo._module_file = real  # type: ignore[assignment]
        code_digest.cache_clear()
    assert {"auscultate.planning.body_model", "auscultate.planning.types", "auscultate.logs.vocabulary"} <= seen
    assert code_digest("auscultate.planning.registration") != code_digest("auscultate.estimators.core")


def test_memo_keys_on_input_and_code(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[float] = []

    def f(a: np.ndarray, side: str, seed: int = 0) -> float:
        calls.append(float(a.sum()))
        return float(a.sum()) + seed

    c = DerivationCache(tmp_path)
    g = c.memo("t", "auscultate.planning.prior", f)
    x = np.arange(6.0)
    assert g(x, "front", seed=1) == g(x, "front", seed=1) == 16.0
    assert len(calls) == 1 and c.hits == 1
    g(x, "back", seed=1)
    g(x.astype(np.float32), "front", seed=1)  # another dtype: another input
    g(x, "front", seed=2)
    assert len(calls) == 4
    # another process (a fresh cache on the same folder) reuses the entries...
    c2 = DerivationCache(tmp_path)
    assert c2.memo("t", "auscultate.planning.prior", f)(x, "front", seed=1) == 16.0 and len(calls) == 4
    # ...unless the code changed
    monkeypatch.setattr(memo, "code_digest", lambda root: "changed")
    assert DerivationCache(tmp_path).memo("t", "auscultate.planning.prior", f)(x, "front", seed=1) == 16.0
    assert len(calls) == 5


@pytest.mark.skipif(not FIXTURE.is_file(), reason="fixture missing")
def test_cached_replay_finds_the_same(tmp_path: Path) -> None:
    c = DerivationCache(tmp_path / "cache")
    first = replay_log(FIXTURE, cache=c)  # recorded on another CPU: equal within the tolerance
    assert first.identical and c.misses > 0 and c.hits == 0
    c2 = DerivationCache(tmp_path / "cache")
    again = replay_log(FIXTURE, cache=c2)
    assert again.identical and c2.misses == 0 and c2.hits == c.misses
    assert (again.compared, again.rounded, again.max_rel_diff) == (first.compared, first.rounded, first.max_rel_diff)
    # a changed registration setting changes the registration's input: derived again, and the
    # replay reports where the decisions part, as without a cache
    c3 = DerivationCache(tmp_path / "cache")
    changed = replay_log(FIXTURE, cache=c3, overrides=["registration.patient_height_m=1.80"])
    plain = replay_log(FIXTURE, overrides=["registration.patient_height_m=1.80"])
    assert c3.misses >= 1
    assert changed.identical == plain.identical and changed.compared == plain.compared
    assert [d.seq for d in changed.divergences] == [d.seq for d in plain.divergences]
