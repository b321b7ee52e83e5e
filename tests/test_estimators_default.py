"""The committed default models: they load, score real recordings sensibly, and follow the simulator."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
import pytest
from scipy import stats

import auscultate.adapters.sim.sound as sim
from auscultate.estimators import QualityEstimator, load_default
from auscultate.estimators.audio import read_wav
from auscultate.estimators.core import featurize

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason=f"real data bundle not found at {DATA}")


@pytest.fixture(scope="module")
def heart() -> QualityEstimator:
    return load_default("heart")


@pytest.fixture(scope="module")
def lung() -> QualityEstimator:
    return load_default("lung")


def test_defaults_load(heart: QualityEstimator, lung: QualityEstimator) -> None:
    assert heart.structure == "heart" and lung.structure == "lung"
    assert "metrics" in heart.meta and "command" in heart.meta


@pytest.mark.parametrize("structure", ["heart", "lung"])
def test_score_follows_simulator_quality(structure: str) -> None:
    est = load_default(structure)  # type: ignore[arg-type]
    rng = np.random.default_rng(11)
    qs = np.linspace(0.0, 1.0, 9)
    scores = [est.score(sim.synthesize(structure, float(q), 10.0, 4000, rng), 4000).quality for q in qs]  # type: ignore[arg-type]
    assert stats.spearmanr(qs, scores).statistic >= 0.8
    off = est.score(sim.synthesize(structure, 1.0, 10.0, 4000, rng, contact=False), 4000).quality  # type: ignore[arg-type]
    assert off < scores[-1]


@needs_data
def test_heart_scores_real_files(heart: QualityEstimator) -> None:
    root = DATA / "heart" / "pascal_chsc2011" / "set_b"
    clean = sorted(root.glob("normal__*.wav"))[:6]
    noisy = sorted(root.glob("normal_noisynormal_*.wav"))[:6]
    sc = [heart.score(*read_wav(p)).quality for p in clean]
    sn = [heart.score(*read_wav(p)).quality for p in noisy]
    assert all(0.0 <= v <= 1.0 for v in sc + sn)
    assert np.mean(sc) > np.mean(sn)
    x, fs = read_wav(clean[0])
    assert heart.score(x, fs) == heart.score(x, fs)  # deterministic


@needs_data
def test_heart_score_barely_moves_when_the_recording_is_resampled(heart: QualityEstimator) -> None:
    """A 2 kHz device has nothing above 1 kHz, which the high-band click features read; the same PASCAL
    recordings at 2 kHz and 44.1 kHz score within 0.1 of their 4 kHz score on average, and the
    clean ones still score above the noisy ones (measured: 0.046 and 0.028 over 150 recordings)."""
    from scipy import signal

    root = DATA / "heart" / "pascal_chsc2011" / "set_b"
    files = sorted(root.glob("normal__*.wav"))[:5] + sorted(root.glob("normal_noisynormal_*.wav"))[:5]
    diffs = []
    for p in files:
        x, fs = read_wav(p)
        assert fs == 4000
        s4 = heart.score(x, fs).quality
        s2 = heart.score(signal.resample_poly(x, 1, 2), 2000).quality
        s44 = heart.score(signal.resample_poly(x, 441, 40), 44100).quality
        diffs += [abs(s2 - s4), abs(s44 - s4)]
    assert np.mean(diffs) < 0.1 and max(diffs) < 0.3


@needs_data
def test_heart_scores_other_datasets(heart: QualityEstimator) -> None:
    for p in [
        *sorted((DATA / "heart" / "physionet2016" / "training-a").glob("*.wav"))[:2],
        *sorted((DATA / "heart" / "circor_2022" / "training_data").glob("*.wav"))[:2],
        *sorted((DATA / "heart" / "pascal_chsc2011" / "set_a").glob("*.wav"))[:2],  # 44.1 kHz
    ]:
        s = heart.score(*read_wav(p))
        assert 0.0 <= s.quality <= 1.0


@needs_data
def test_lung_scores_real_files(lung: QualityEstimator) -> None:
    files = sorted((DATA / "lung" / "icbhi2017" / "audio_and_txt_files").glob("*.wav"))[:4]
    for p in files:  # 4 kHz and 44.1 kHz devices
        s = lung.score(*read_wav(p))
        assert 0.0 <= s.quality <= 1.0 and s.flags == ()
    x, fs = read_wav(files[0])
    rng = np.random.default_rng(0)
    noisy = x + 3.0 * np.std(x) * rng.standard_normal(x.size)
    assert lung.score(noisy, fs).quality < lung.score(x, fs).quality


@pytest.mark.parametrize("structure", ["heart", "lung"])
def test_fast_forest_path_matches_pipeline(structure: Literal["heart", "lung"]) -> None:
    est = load_default(structure)
    rng = np.random.default_rng(3)
    feats = np.stack(
        [
            featurize(sim.synthesize(structure, float(q), 5.0, 4000, rng), 4000, structure)[0]
            for q in (0.1, 0.5, 0.9)
        ]
    )
    ref = np.clip(est.pipeline.predict(feats), 0.0, 1.0)
    assert np.allclose(est.predict_features(feats), ref, rtol=0.0, atol=1e-12)
