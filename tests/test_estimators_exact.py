"""The fast scoring path (issue 28) scores bit for bit as before: :func:`denoise` against
noisereduce itself (:func:`denoise_reference`), the other rewritten pieces against the functions they
replace, and whole scores (quality, window scores, features, window feature rows) against
:func:`reference_path` (noisereduce's gate, scipy's sosfilt and hilbert, numpy's quantiles, scikit-learn's
own predictions), on real recordings (skipped without the data bundle) and synthetic ones at 2, 4 and
44.1 kHz. ``tests/test_estimators_saved.py`` compares with outputs saved from the code before."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy import signal

import auscultate.adapters.sim.sound as sim
import auscultate.estimators.audio as audio
from auscultate.estimators import features, load_default
from auscultate.estimators.audio import denoise, denoise_reference, read_wav
from auscultate.estimators.core import WindowRule, featurize, featurize_windows, reference_path

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason=f"real data bundle not found at {DATA}")


def _same_score(est, x: np.ndarray, rate: int) -> None:  # type: ignore[no-untyped-def]
    rule = WindowRule(3.0, 3.0, 0.25)
    new = est.score(x, rate)
    rows = featurize_windows(x, rate, est.structure, rule)[0]
    whole = featurize(x, rate, est.structure)[0]
    with reference_path():
        old = est.score(x, rate)
        old_rows = featurize_windows(x, rate, est.structure, rule)[0]
        old_whole = featurize(x, rate, est.structure)[0]
        old_pred = est.predict_features(old_rows)
    assert audio.denoise is denoise and features._Sorted is features._SortedFast  # restored
    assert new.quality == old.quality and new.flags == old.flags and new.windows == old.windows
    assert new.features == old.features  # every float equal (dict equality compares them exactly)
    assert np.array_equal(rows, old_rows) and np.array_equal(whole, old_whole)
    assert np.array_equal(est.predict_features(rows), old_pred)


def test_quantiles_are_numpys_bit_for_bit() -> None:
    rng = np.random.default_rng(3)
    for i in range(400):
        n = int(rng.integers(1, 300))
        a = rng.normal(size=n) * 10 ** rng.uniform(-4, 4)
        if i % 4 == 1:
            a = np.round(a, 1)  # ties
        if i % 4 == 2 and n > 2:
            a[rng.integers(n)] = np.inf
        if i % 40 == 3:
            a[rng.integers(n)] = np.nan
        if i % 40 == 5 and n > 3:
            a[:3] = [0.0, -0.0, 0.0]  # signed zeros: numpy's own functions
        s = features._SortedFast(a)
        with np.errstate(invalid="ignore"):
            want = [np.quantile(a, q) for q in (0.0, 0.1, 0.5, 0.9, 0.95, 0.99, 0.999, 1.0)]
            want += [np.percentile(a, p) for p in (10, 50, 90, 95)] + [np.median(a)]
        got = [s.q(q) for q in (0.0, 0.1, 0.5, 0.9, 0.95, 0.99, 0.999, 1.0)]
        got += [s.p(p) for p in (10, 50, 90, 95)] + [s.median()]
        assert np.array_equal(np.array(got), np.array(want, dtype=float), equal_nan=True), (i, got, want)


def test_hilbert_stft_and_mask_smoothing_are_scipys_bit_for_bit() -> None:
    rng = np.random.default_rng(4)
    for n in (255, 256, 1001, 12000):
        x = rng.normal(size=n)
        assert np.array_equal(features._hilbert(x, n), signal.hilbert(x, N=n))
    for n in (1024, 12_345, 42_048):
        x = rng.normal(size=n)
        chunk = np.zeros(n + 2048)
        chunk[1024 : 1024 + n] = x
        want = signal.stft(chunk, nfft=256, noverlap=192, nperseg=256, padded=False)[2]
        got = audio._stft(x, 1024, audio._stft_window(256), 64)
        assert np.array_equal(got, want) and got.strides == want.strides  # layout too: sums follow it
    smoothing, _ = audio._gate_constants(4000)
    for frames in (60, 301, 658):
        mask = (rng.random((129, frames)) > 0.6).astype(float)
        for _ in range(2):  # the second call reuses the kernel's transform
            want = signal.fftconvolve(mask, smoothing, mode="same")
            assert np.array_equal(audio._fftconvolve_same(mask, smoothing), want)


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
def test_synthetic_scores_unchanged(structure: str) -> None:
    est = load_default(structure)  # type: ignore[arg-type]
    rng = np.random.default_rng(5)
    cases = ((0.8, 10.0, 4000), (0.3, 6.0, 2000), (0.6, 2.5, 44100), (0.5, 4.0, 44100), (0.9, 10.0, 44100))
    for q, secs, rate in cases:
        x = sim.synthesize(structure, q, secs, rate, rng)  # type: ignore[arg-type]
        _same_score(est, x, rate)


@needs_data
def test_real_recordings_score_unchanged() -> None:
    heart_files = sorted((DATA / "heart").rglob("*.wav"))[:4]
    lung_files = sorted((DATA / "lung").rglob("*.wav"))[:2]
    assert heart_files and lung_files
    for structure, files in (("heart", heart_files), ("lung", lung_files)):
        est = load_default(structure)  # type: ignore[arg-type]
        for f in files:
            x, rate = read_wav(f)
            _same_score(est, x[: 20 * rate], rate)
