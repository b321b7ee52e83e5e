"""Level detectors and heart-cycle regularity features added for issue 4, and the corpus rate fix."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from auscultate.estimators.audio import WORKING_RATE, preprocess
from auscultate.estimators.degrade import degrade
from auscultate.estimators.features import FEATURE_NAMES, LUNG_DETECTORS, extract_features
from tests.signals import heart_like as _heart_like

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def _lung_like(seconds: float, fs: int, rng: np.random.Generator) -> np.ndarray:
    """Band-limited noise (200-1000 Hz) amplitude-modulated at a breathing rate of 15 /min."""
    from scipy import signal

    n = int(seconds * fs)
    sos = signal.butter(4, [200, 1000], btype="bandpass", fs=fs, output="sos")
    t = np.arange(n) / fs
    return 0.1 * signal.sosfilt(sos, rng.standard_normal(n)) * (1.2 + np.sin(2 * np.pi * 0.25 * t))


def _feats(x: np.ndarray, structure: str = "lung") -> dict[str, float]:
    raw, clean = preprocess(x, 4000, structure)  # type: ignore[arg-type]
    v = extract_features(raw, clean, structure, original=x)  # type: ignore[arg-type]
    return dict(zip(FEATURE_NAMES, v, strict=True))


def test_new_features_are_named_once_and_detectors_exist() -> None:
    assert len(set(FEATURE_NAMES)) == len(FEATURE_NAMES)
    assert set(LUNG_DETECTORS) <= set(FEATURE_NAMES)
    for name in ("tonal_prom", "tonal_share", "beat_regularity", "seg_periodic_share", "hi_band_loss"):
        assert name in FEATURE_NAMES


def test_tonal_features_follow_hum_level() -> None:
    rng = np.random.default_rng(10)
    x = _lung_like(10.0, 4000, rng)
    clean = _feats(x)
    lo = _feats(degrade(x, 4000, "hum", 0.2, np.random.default_rng(1)))
    hi = _feats(degrade(x, 4000, "hum", 0.8, np.random.default_rng(1)))
    assert clean["tonal_prom"] < 1.0 < lo["tonal_prom"]
    assert clean["tonal_share"] < lo["tonal_share"] < hi["tonal_share"]


def test_dropout_frac_grows_with_dropout_level() -> None:
    """With the old median reference a recording that is mostly dropout scored near 0."""
    rng = np.random.default_rng(11)
    x = _lung_like(10.0, 4000, rng)
    f0 = _feats(x)["dropout_frac"]
    f5 = _feats(degrade(x, 4000, "dropout", 0.5, np.random.default_rng(2)))["dropout_frac"]
    f9 = _feats(degrade(x, 4000, "dropout", 0.95, np.random.default_rng(2)))["dropout_frac"]
    assert f0 < 0.02
    assert 0.3 < f5 < f9
    assert f9 > 0.7


def test_lost_frac_combines_clipping_and_dropout() -> None:
    rng = np.random.default_rng(14)
    x = _lung_like(10.0, 4000, rng)
    assert _feats(x)["lost_frac"] < 0.05
    clipped = _feats(degrade(x, 4000, "clip", 0.6, np.random.default_rng(5)))
    assert clipped["lost_frac"] == pytest.approx(0.6, abs=0.05)
    dropped = _feats(degrade(x, 4000, "dropout", 0.5, np.random.default_rng(5)))
    assert dropped["lost_frac"] == pytest.approx(dropped["dropout_frac"]) and dropped["lost_frac"] > 0.3


def test_heart_regularity_features_separate_beats_from_noise() -> None:
    rng = np.random.default_rng(12)
    beats = _feats(_heart_like(8.0, 4000, rng), "heart")
    noise = _feats(rng.standard_normal(32000), "heart")
    assert beats["beat_regularity"] > noise["beat_regularity"] + 0.3
    assert beats["seg_periodicity_med"] > noise["seg_periodicity_med"] + 0.2
    assert beats["seg_periodic_share"] == pytest.approx(1.0)
    assert beats["env_peak_interval_cv"] < noise["env_peak_interval_cv"]


def test_muffle_and_rub_move_their_detectors() -> None:
    rng = np.random.default_rng(13)
    x = _lung_like(10.0, 4000, rng)
    clean = _feats(x)
    muffled = degrade(x, 4000, "muffle", 0.6, np.random.default_rng(3), band_hi=1000.0)
    assert _feats(muffled)["hi_band_loss"] < clean["hi_band_loss"] - 0.3
    rub = _feats(degrade(x, 4000, "rub", 0.7, np.random.default_rng(4)))
    assert rub["hf_burst_share"] > clean["hf_burst_share"]


@pytest.mark.skipif(not (DATA / "lung" / "icbhi2017").is_dir(), reason="../shared/data/lung/icbhi2017 absent")
def test_lung_degradations_are_made_at_the_working_rate() -> None:
    from auscultate.estimators.corpus import build_corpus

    samples = build_corpus("lung", DATA, seed=0, n_degrade=1, n_sim=0, max_sources=3)
    deg = [s for s in samples if s.kind == "degraded"]
    assert deg and all(s.rate == WORKING_RATE for s in deg)


def test_train_rejects_unknown_feature_set(tmp_path: Path) -> None:
    from typing import Any, cast

    from auscultate.estimators.spec import TrainSpec
    from auscultate.estimators.train import TrainError, train

    with pytest.raises(TrainError, match="features"):
        spec = TrainSpec("lung", no_data=True, out=tmp_path, features=cast(Any, "some"), sim_module="")
        train(spec, progress=False)


def _band_noise(n: int, lo: float, hi: float, rng: np.random.Generator) -> np.ndarray:
    from scipy import signal

    sos = signal.butter(4, [lo, hi], btype="bandpass", fs=4000, output="sos")
    return np.asarray(signal.sosfilt(sos, rng.standard_normal(n)))


def test_beat_synchrony_tells_a_murmur_from_noise_of_the_same_band() -> None:
    """A systolic murmur (150-500 Hz noise gated to every systole) repeats with the heart cycle; the
    same noise gated at random times does not. The older features scored both alike."""
    rng = np.random.default_rng(20)
    fs, secs = 4000, 10.0
    beats = _heart_like(secs, fs, rng, noise=0.01)
    n = beats.size
    t = np.arange(n) / fs
    hiss = _band_noise(n, 150.0, 500.0, rng)
    systole = ((np.mod(t, 0.8) > 0.1) & (np.mod(t, 0.8) < 0.3)).astype(float)
    shuffled = np.zeros(n)
    for _ in range(int(secs / 0.8)):  # as many 0.2 s bursts, at random times
        s = int(rng.integers(0, n - int(0.2 * fs)))
        shuffled[s : s + int(0.2 * fs)] = 1.0
    murmur = _feats(beats + 0.15 * hiss * systole, "heart")
    noise = _feats(beats + 0.15 * hiss * shuffled, "heart")
    assert murmur["bandper_200_400_hr"] > noise["bandper_200_400_hr"] + 0.3
    assert murmur["st_periodicity_mid"] > noise["st_periodicity_mid"] + 0.2
    assert murmur["st_periodicity_best"] >= murmur["st_periodicity_hr"] - 1e-9
    assert murmur["st_periodicity_hr"] > 0.5


def test_broadband_clicks_raise_the_peak_high_band_ratio() -> None:
    rng = np.random.default_rng(21)
    beats = _heart_like(8.0, 4000, rng, noise=0.01)
    clicks = np.zeros(beats.size)
    for s in rng.integers(0, beats.size - 40, size=12):
        clicks[s : s + 40] += rng.standard_normal(40) * np.hanning(40)
    clean = _feats(beats, "heart")
    clicky = _feats(beats + 0.3 * clicks, "heart")
    for name in ("hf_peak_ratio_800_1600", "hf_peak_ratio_500_1000", "hf_lf_peak99"):
        assert clicky[name] > clean[name] + 0.5, name
    assert clicky["hf_click_rate"] > clean["hf_click_rate"]


def test_beat_sync_features_on_a_short_recording_skip_only_the_cycle_lags() -> None:
    """1.2 s is shorter than the longest heart-cycle lag searched (1.6 s): the lag features stay 0,
    the frame statistics are still computed."""
    f = _feats(_heart_like(1.2, 4000, np.random.default_rng(22)), "heart")
    assert f["bandper_25_100_hr"] == 0.0 and f["st_periodicity_best"] == 0.0
    assert f["lf_q95_spread"] > 0.5


def test_kurtosis_and_skew_match_scipy_bit_for_bit() -> None:
    from scipy import stats

    from auscultate.estimators.features import _kurtosis, _skew

    rng = np.random.default_rng(9)
    for i in range(60):
        x = rng.standard_normal(int(rng.integers(20, 30000))) * rng.uniform(0.01, 100) + rng.uniform(-5, 5)
        if i % 3 == 0:
            x = x**3
        assert _kurtosis(x) == float(stats.kurtosis(x, fisher=True, bias=True))
        assert _skew(x) == float(stats.skew(x, bias=True))
    assert np.isnan(_kurtosis(np.ones(100))) and np.isnan(_skew(np.ones(100)))
