"""Scoring gives bit for bit the scores and feature rows saved from the code before the fast paths of issue 28
(``tests/fixtures/scoring_exact/*.npz``, written once by ``python -m tests.test_estimators_saved --write``
with that code): window rows, whole-recording rows and scores of both default models on simulated recordings
at 2, 4 and 44.1 kHz, 4 s and 10 s long, and on real ones (skipped without the data bundle)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

import auscultate.adapters.sim.sound as sim
from auscultate.estimators import load_default
from auscultate.estimators.audio import read_wav
from auscultate.estimators.core import WindowRule, featurize, featurize_windows

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
SAVED = REPO / "tests" / "fixtures" / "scoring_exact"
RULE = WindowRule(3.0, 3.0, 0.25)  # the heart model's rule; lung is scored by it here too
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason=f"real data bundle not found at {DATA}")

REAL = (  # (structure, path under DATA): 2 kHz, 4 kHz and 44.1 kHz heart; 4 kHz and 44.1 kHz lung
    ("heart", "heart/physionet2016/training-a/a0036.wav"),
    ("heart", "heart/physionet2016/training-a/a0109.wav"),
    ("heart", "heart/circor_2022/training_data/49669_MV.wav"),
    ("heart", "heart/circor_2022/training_data/50238_AV.wav"),
    ("heart", "heart/pascal_chsc2011/set_a/artifact__201012172012.wav"),
    ("heart", "heart/pascal_chsc2011/set_a/artifact__201105040918.wav"),
    ("lung", "lung/icbhi2017/audio_and_txt_files/102_1b1_Ar_sc_Meditron.wav"),
    ("lung", "lung/icbhi2017/audio_and_txt_files/104_1b1_Al_sc_Litt3200.wav"),
)
SECONDS = (4.0, 10.0)


def _simulated() -> list[tuple[str, str, np.ndarray, int]]:
    out = []
    rng = np.random.default_rng(28)
    for structure in ("heart", "lung"):
        for rate in (2000, 4000, 44100):
            for secs in SECONDS:
                q = float(rng.uniform(0.2, 0.95))
                x = sim.synthesize(structure, q, secs, rate, rng)  # type: ignore[arg-type]
                out.append((f"sim_{structure}_{rate}_{secs:g}s", structure, x, rate))
    return out


def _real() -> list[tuple[str, str, np.ndarray, int]]:
    out = []
    for structure, rel in REAL:
        x, rate = read_wav(DATA / rel)
        for secs in SECONDS:
            out.append((f"{rel}_{secs:g}s", structure, x[: int(secs * rate)], rate))
    return out


def _outputs(structure: str, x: np.ndarray, rate: int) -> dict[str, np.ndarray]:
    est = load_default(structure)  # type: ignore[arg-type]
    s = est.score(x, rate)
    rows = featurize_windows(x, rate, structure, RULE)[0]  # type: ignore[arg-type]
    whole = featurize(x, rate, structure)[0]  # type: ignore[arg-type]
    return {
        "quality": np.array([s.quality]),
        "windows": np.array(s.windows, dtype=float),
        "features": np.array(list(s.features.values())),
        "rows": rows,
        "whole": whole,
        "predict_rows": est.predict_features(rows),
        "predict_whole": est.predict_features(whole),
    }


def _check(cases: list[tuple[str, str, np.ndarray, int]], saved: Path) -> None:
    ref = np.load(saved)
    for key, structure, x, rate in cases:
        got = _outputs(structure, x, rate)
        for name, v in got.items():
            want = ref[f"{key}|{name}"]
            assert v.shape == want.shape and np.array_equal(v, want), f"{key}: {name} differs"


def test_simulated_scores_and_rows_as_saved() -> None:
    _check(_simulated(), SAVED / "simulated.npz")


@needs_data
def test_real_scores_and_rows_as_saved() -> None:
    _check(_real(), SAVED / "real.npz")


def _write() -> None:  # pragma: no cover - run once with the code before issue 28's fast paths
    SAVED.mkdir(parents=True, exist_ok=True)
    for name, cases in (("simulated", _simulated()), ("real", _real())):
        arrays = {f"{k}|{n}": v for k, s, x, r in cases for n, v in _outputs(s, x, r).items()}
        np.savez_compressed(SAVED / f"{name}.npz", **arrays)  # type: ignore[arg-type]


if __name__ == "__main__" and "--write" in sys.argv:
    _write()
