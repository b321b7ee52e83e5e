"""The fast scoring path (issue 28) scores bit for bit as before: :func:`denoise` against
noisereduce itself (:func:`denoise_reference`), and whole scores (quality, window scores, features) with
the reference denoise and ``scipy.signal.sosfilt`` itself patched in, on real recordings (skipped without the data bundle) and synthetic ones."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import auscultate.adapters.sim.sound as sim
import auscultate.estimators.audio as audio
from auscultate.estimators import load_default
from auscultate.estimators.audio import denoise, denoise_reference, read_wav

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason=f"real data bundle not found at {DATA}")


def _same_score(est, x: np.ndarray, rate: int, monkeypatch: pytest.MonkeyPatch) -> None:  # type: ignore[no-untyped-def]
    new = est.score(x, rate)
    with monkeypatch.context() as mp:
        mp.setattr(audio, "denoise", denoise_reference)
        mp.setattr(audio, "_SOSFILT", None)  # scipy.signal.sosfilt itself
        old = est.score(x, rate)
    assert new.quality == old.quality and new.flags == old.flags and new.windows == old.windows
    assert new.features == old.features  # every float equal (dict equality compares them exactly)


def test_denoise_is_noisereduce_bit_for_bit() -> None:
    rng = np.random.default_rng(0)
    for i in range(12):
        n = int(rng.integers(4 * audio.NR_N_FFT, 50_000))
        if i % 3 == 0:
            x = sim.synthesize("heart", float(rng.uniform()), n / 4000, 4000, rng).astype(float)
        elif i % 3 == 1:
            x = sim.synthesize("lung", float(rng.uniform()), n / 4000, 4000, rng).astype(float)
        else:
            x = rng.normal(size=n) * rng.uniform(0.1, 3.0)
        assert np.array_equal(denoise(x), denoise_reference(x))
    short = rng.normal(size=4 * audio.NR_N_FFT - 1)
    assert denoise(short) is short  # too short to gate: returned as given, as before


@pytest.mark.parametrize("structure", ["heart", "lung"])
def test_synthetic_scores_unchanged(structure: str, monkeypatch: pytest.MonkeyPatch) -> None:
    est = load_default(structure)  # type: ignore[arg-type]
    rng = np.random.default_rng(5)
    for q, secs, rate in ((0.8, 10.0, 4000), (0.3, 6.0, 2000), (0.6, 2.5, 44100)):
        x = sim.synthesize(structure, q, secs, rate, rng)  # type: ignore[arg-type]
        _same_score(est, x, rate, monkeypatch)


@needs_data
def test_real_recordings_score_unchanged(monkeypatch: pytest.MonkeyPatch) -> None:
    heart_files = sorted((DATA / "heart").rglob("*.wav"))[:4]
    lung_files = sorted((DATA / "lung").rglob("*.wav"))[:2]
    assert heart_files and lung_files
    for structure, files in (("heart", heart_files), ("lung", lung_files)):
        est = load_default(structure)  # type: ignore[arg-type]
        for f in files:
            x, rate = read_wav(f)
            _same_score(est, x[: 20 * rate], rate, monkeypatch)
