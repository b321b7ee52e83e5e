"""Input validation, flags, pre-processing and features of the quality estimators."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from auscultate.estimators import AudioError, QualityEstimator
from auscultate.estimators.audio import WORKING_RATE, preprocess, read_wav, to_working_rate, validate_audio
from auscultate.estimators.core import featurize
from auscultate.estimators.degrade import KINDS, DegradeError, degrade
from auscultate.estimators.features import FEATURE_NAMES, clip_fraction, extract_features, sample_entropy
from tests.signals import heart_like as _heart_like


class _Const:
    """A stand-in regressor predicting the mean of a feature (keeps these tests model-free)."""

    def predict(self, x: np.ndarray) -> np.ndarray:
        return np.full(len(x), 0.42)


EST = QualityEstimator("heart", _Const())


def test_validate_rejects_bad_input() -> None:
    with pytest.raises(AudioError, match="mono"):
        validate_audio(np.zeros((100, 2)), 4000)
    with pytest.raises(AudioError, match="NaN"):
        validate_audio(np.array([0.0, np.nan, 1.0]), 4000)
    with pytest.raises(AudioError, match="empty"):
        validate_audio(np.array([]), 4000)
    with pytest.raises(AudioError, match="unsupported"):
        validate_audio(np.zeros(100), 100)
    with pytest.raises(AudioError, match="integer"):
        validate_audio(np.zeros(100), 4000.5)  # type: ignore[arg-type]
    with pytest.raises(AudioError, match="numeric"):
        validate_audio(np.array(["a", "b"]), 4000)


def test_validate_accepts_int16_and_column() -> None:
    x = validate_audio((np.ones((50, 1)) * 16384).astype(np.int16), 4000)
    assert x.shape == (50,) and x.dtype == np.float64
    assert x[0] == pytest.approx(0.5)


def test_errors_are_value_errors_with_one_line() -> None:
    with pytest.raises(ValueError) as info:
        EST.score(np.zeros((10, 3)), 4000)
    assert "\n" not in str(info.value)


def test_flags_give_zero_quality() -> None:
    rng = np.random.default_rng(0)
    short = EST.score(_heart_like(0.8, 4000, rng), 4000)
    assert short.quality == 0.0 and "too_short" in short.flags
    silent = EST.score(np.zeros(40000), 4000)
    assert silent.quality == 0.0 and silent.flags == ("silent",)
    x = _heart_like(5.0, 4000, rng)
    clipped = EST.score(np.clip(x * 20, -1, 1), 4000)
    assert clipped.quality == 0.0 and clipped.flags == ("clipped",)
    ok = EST.score(x, 4000)
    assert ok.flags == () and ok.quality == pytest.approx(0.42)
    assert set(ok.features) == set(FEATURE_NAMES)


@pytest.mark.parametrize("fs", [2000, 4000, 44100])
def test_all_sample_rates_give_similar_features(fs: int) -> None:
    rng = np.random.default_rng(1)
    ref = _heart_like(6.0, 4000, np.random.default_rng(1))
    f_ref, _ = featurize(ref, 4000, "heart")
    x = _heart_like(6.0, fs, rng)
    f, flags = featurize(x, fs, "heart")
    assert flags == ()
    assert np.all(np.isfinite(f))
    i = FEATURE_NAMES.index("periodicity_heart")
    assert abs(f[i] - f_ref[i]) < 0.15


def test_periodic_beats_noise() -> None:
    rng = np.random.default_rng(2)
    raw_p, clean_p = preprocess(_heart_like(8.0, 4000, rng), 4000, "heart")
    raw_n, clean_n = preprocess(rng.standard_normal(32000), 4000, "heart")
    fp = dict(zip(FEATURE_NAMES, extract_features(raw_p, clean_p, "heart"), strict=True))
    fn = dict(zip(FEATURE_NAMES, extract_features(raw_n, clean_n, "heart"), strict=True))
    assert fp["periodicity_heart"] > fn["periodicity_heart"] + 0.2
    assert fp["inband_frac"] > fn["inband_frac"]


def test_sample_entropy_orders_regular_below_random() -> None:
    rng = np.random.default_rng(3)
    regular = np.sin(np.linspace(0, 20 * np.pi, 300))
    assert sample_entropy(regular) < sample_entropy(rng.standard_normal(300))


def test_clip_fraction() -> None:
    rng = np.random.default_rng(4)
    x = rng.standard_normal(10000)
    assert clip_fraction(x) < 0.001
    assert clip_fraction(np.clip(x, -0.5, 0.5)) > 0.3


def test_resample_length() -> None:
    x = np.zeros(44100)
    assert to_working_rate(x, 44100).size == WORKING_RATE


@pytest.mark.parametrize("kind", KINDS)
def test_degradations_keep_shape_and_hurt(kind: str) -> None:
    rng = np.random.default_rng(5)
    x = _heart_like(4.0, 4000, rng, noise=0.0)
    noise = rng.standard_normal(8000)
    y0 = degrade(x, 4000, kind, 0.0, np.random.default_rng(6), noise=noise)
    y1 = degrade(x, 4000, kind, 1.0, np.random.default_rng(6), noise=noise)
    assert y1.shape == x.shape and np.all(np.isfinite(y1))
    err0 = np.mean((y0 - x) ** 2)
    err1 = np.mean((y1 - x) ** 2)
    assert err1 > err0


def test_degrade_errors() -> None:
    with pytest.raises(DegradeError):
        degrade(np.zeros(10), 4000, "wobble", 0.5, np.random.default_rng(0))
    with pytest.raises(DegradeError):
        degrade(np.zeros(10), 4000, "noise", 0.5, np.random.default_rng(0))
    with pytest.raises(DegradeError):
        degrade(np.zeros(10), 4000, "clip", 1.5, np.random.default_rng(0))


def test_read_wav(tmp_path: Path) -> None:
    p = tmp_path / "a.wav"
    sf.write(p, np.zeros(4000), 4000)
    x, fs = read_wav(p)
    assert fs == 4000 and x.shape == (4000,)
    sf.write(tmp_path / "st.wav", np.zeros((100, 2)), 4000)
    with pytest.raises(AudioError, match="channels"):
        read_wav(tmp_path / "st.wav")
    (tmp_path / "bad.wav").write_bytes(b"not audio at all")
    with pytest.raises(AudioError, match="cannot read"):
        read_wav(tmp_path / "bad.wav")
    with pytest.raises(AudioError, match="does not exist"):
        read_wav(tmp_path / "nope.wav")


def test_sosfiltfilt_matches_scipy_bit_for_bit() -> None:
    from scipy import signal

    from auscultate.estimators.audio import sosfiltfilt

    rng = np.random.default_rng(4)
    filters = [
        signal.butter(2, 8.0, btype="lowpass", fs=4000, output="sos"),
        signal.butter(2, 400.0, btype="lowpass", fs=4000, output="sos"),
        signal.butter(4, [50.0, 250.0], btype="bandpass", fs=4000, output="sos"),
        signal.butter(4, [200.0, 1000.0], btype="bandpass", fs=2000 * 2, output="sos"),
    ]
    for sos in filters:
        for n in (40, 1000, 12000, 40001):
            x = rng.standard_normal(n) * 3.0 + 0.5
            assert np.array_equal(sosfiltfilt(sos, x), signal.sosfiltfilt(sos, x))
            pad = min(3 * (2 * len(sos) + 1), n - 1)
            assert np.array_equal(sosfiltfilt(sos, x, padlen=pad), signal.sosfiltfilt(sos, x, padlen=pad))
        assert np.array_equal(sosfiltfilt(sos, x, padlen=0), signal.sosfiltfilt(sos, x, padlen=0))
    with pytest.raises(ValueError, match="greater than padlen"):
        sosfiltfilt(filters[0], np.ones(5))
