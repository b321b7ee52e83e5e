"""Tests for the simulator's stethoscope sound synthesizer (adapters/sim/sound.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from scipy import stats

from auscultate.adapters.sim.sound import SoundSynthesisError, force_factor, load_clean_sources, synthesize

FS = 4000


def _clean_source(seconds: float = 3.0, fs: int = FS) -> np.ndarray:
    """A deterministic heart-like source: 70 Hz bursts once per 0.8 s."""
    t = np.arange(int(seconds * fs)) / fs
    env = np.exp(-0.5 * ((np.mod(t, 0.8) - 0.05) / 0.02) ** 2)
    return env * np.sin(2 * np.pi * 70 * t)


def _clarity(out: np.ndarray, src: np.ndarray) -> float:
    """Squared correlation of the output with the known clean source: target share of the power."""
    return float(np.corrcoef(out, src[: out.size])[0, 1] ** 2)


@pytest.mark.parametrize("structure", ["heart", "lung"])
@pytest.mark.parametrize("fs", [2000, 4000, 44100])
def test_shape_dtype_range(structure: str, fs: int) -> None:
    x = synthesize(structure, 0.7, 2.0, fs, np.random.default_rng(0), murmur=True)  # type: ignore[arg-type]
    assert x.dtype == np.float32
    assert x.shape == (2 * fs,)
    assert np.all(np.isfinite(x))
    assert float(np.max(np.abs(x))) <= 1.0
    assert float(np.std(x)) > 1e-3


def test_deterministic_given_seed() -> None:
    a = synthesize("heart", 0.5, 3.0, FS, np.random.default_rng(7))
    b = synthesize("heart", 0.5, 3.0, FS, np.random.default_rng(7))
    c = synthesize("heart", 0.5, 3.0, FS, np.random.default_rng(8))
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_clarity_rises_with_quality() -> None:
    src = _clean_source(4.0)
    qs = np.linspace(0.0, 1.0, 9)
    cl = [
        _clarity(
            synthesize("heart", float(q), 4.0, FS, np.random.default_rng(1), source=src, source_rate=FS), src
        )
        for q in qs
    ]
    assert stats.spearmanr(qs, cl).statistic > 0.95
    assert cl[-1] > 0.9 and cl[0] < 0.2


def test_force_away_from_7n_and_no_contact_reduce_clarity() -> None:
    src = _clean_source(4.0)

    def clar(**kw: object) -> float:
        out = synthesize("heart", 0.9, 4.0, FS, np.random.default_rng(2), source=src, source_rate=FS, **kw)  # type: ignore[arg-type]
        return _clarity(out, src)

    at7 = clar(force_n=7.0)
    assert clar(force_n=2.5) < at7
    assert clar(force_n=14.0) < at7
    assert clar(contact=False) < 0.05


def test_force_factor() -> None:
    assert force_factor(7.0) == pytest.approx(1.0)
    vals = [force_factor(f) for f in (0.0, 1.0, 3.0, 5.0, 7.0, 9.0, 12.0, 20.0)]
    assert all(0.0 <= v <= 1.0 for v in vals)
    assert vals[0] == 0.0
    assert vals[:5] == sorted(vals[:5])
    assert vals[4:] == sorted(vals[4:], reverse=True)
    with pytest.raises(SoundSynthesisError):
        force_factor(float("nan"))


def test_source_is_resampled_and_looped() -> None:
    src = _clean_source(1.0, fs=8000)
    out = synthesize("heart", 1.0, 3.0, FS, np.random.default_rng(3), source=src, source_rate=8000)
    assert out.shape == (3 * FS,)
    ref = np.tile(_clean_source(1.0, fs=FS), 3)
    assert _clarity(out, ref) > 0.8


def test_lung_has_breathing_envelope() -> None:
    x = synthesize("lung", 1.0, 12.0, FS, np.random.default_rng(4), resp_rate_bpm=15.0)
    frames = np.sqrt((x[: (x.size // 400) * 400].reshape(-1, 400) ** 2).mean(axis=1))
    assert frames.max() / np.median(frames) > 1.5  # inspiration louder than expiration


@pytest.mark.parametrize(
    "kwargs",
    [
        {"quality": 1.5},
        {"quality": float("nan")},
        {"seconds": 0.0},
        {"sample_rate": 100},
        {"heart_rate_bpm": 500.0},
        {"structure": "liver"},
    ],
)
def test_bad_arguments_raise_typed_error(kwargs: dict[str, object]) -> None:
    args: dict[str, object] = {"structure": "heart", "quality": 0.5, "seconds": 1.0, "sample_rate": FS}
    args.update(kwargs)
    with pytest.raises(SoundSynthesisError):
        synthesize(rng=np.random.default_rng(0), **args)  # type: ignore[arg-type]


def test_source_without_rate_raises() -> None:
    with pytest.raises(SoundSynthesisError, match="source_rate"):
        synthesize("heart", 0.5, 1.0, FS, np.random.default_rng(0), source=np.ones(100))


def test_load_clean_sources(tmp_path: Path) -> None:
    (tmp_path / "heart").mkdir()
    sf.write(tmp_path / "heart" / "a.wav", _clean_source(1.0), FS)
    sf.write(tmp_path / "heart" / "b.wav", np.stack([_clean_source(1.0)] * 2, axis=1), FS)
    got = load_clean_sources(tmp_path, "heart")
    assert len(got) == 2
    assert all(x.ndim == 1 and r == FS for x, r in got)
    (tmp_path / "empty").mkdir()
    with pytest.raises(SoundSynthesisError, match="no readable"):
        load_clean_sources(tmp_path / "empty", "lung")
    with pytest.raises(SoundSynthesisError, match="does not exist"):
        load_clean_sources(tmp_path / "missing", "heart")


def test_a_heartbeat_starting_on_the_last_sample_does_not_break_the_synthesizer():
    """Regression: a beat whose window covered only the final sample crashed (seen in `bench exam`)."""
    import numpy as np

    from auscultate.adapters.sim.sound import _tone_burst

    t = np.array([9.99975])
    out = _tone_burst(t, 10.0, 0.1, 45.0, 65.0, np.random.default_rng(0))
    assert out.shape == (1,) and np.isfinite(out).all()


def test_sound_follows_a_force_trace() -> None:
    """With the contact force over the recording (an arm with dynamics), the target follows it: present
    while pressed at 7 N, gone where the force falls to 0 (off the skin: the off-skin noise level)."""
    fs = 2000
    t = np.arange(4 * fs) / fs
    tone = np.sin(2 * np.pi * 60.0 * t)
    half = 2 * fs

    def corr(x: np.ndarray, sl: slice) -> float:
        return abs(float(np.corrcoef(x[sl], tone[sl])[0, 1]))

    held = synthesize("heart", 1.0, 4.0, fs, np.random.default_rng(0), source=tone, source_rate=fs,
                      force_trace=np.full(200, 7.0))
    lost = synthesize("heart", 1.0, 4.0, fs, np.random.default_rng(0), source=tone, source_rate=fs,
                      force_trace=np.r_[np.full(100, 7.0), np.zeros(100)])
    first, second = slice(0, half - fs // 10), slice(half + fs // 10, None)
    assert corr(held, first) > 0.8 and corr(held, second) > 0.8
    assert corr(lost, first) > 0.8 and corr(lost, second) < 0.2
    light = synthesize("heart", 1.0, 4.0, fs, np.random.default_rng(0), source=tone, source_rate=fs,
                       force_trace=np.full(200, 2.0))
    assert corr(light, first) < corr(held, first) - 0.1  # a light press: more noise
    with pytest.raises(SoundSynthesisError, match="force_trace"):
        synthesize("heart", 1.0, 1.0, fs, np.random.default_rng(0), force_trace=np.array([7.0, np.nan]))
