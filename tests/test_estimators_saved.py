"""Scoring gives bit for bit the scores and feature rows saved from the code before the fast paths of issue 28
(``tests/fixtures/scoring_exact/*.npz``, written once by ``python -m tests.test_estimators_saved --write``
with that code): window rows, whole-recording rows and scores of both default models on simulated recordings
at 2, 4 and 44.1 kHz, 4 s and 10 s long (real recordings are checked against the old path at test time,
``tests/test_estimators_exact.py``: no numbers derived from the data bundle are kept here)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

import auscultate.adapters.sim.sound as sim
from auscultate.estimators import load_default
from auscultate.estimators.core import WindowRule, featurize, featurize_windows

REPO = Path(__file__).resolve().parents[1]
SAVED = REPO / "tests" / "fixtures" / "scoring_exact"
RULE = WindowRule(3.0, 3.0, 0.25)  # the heart model's rule; lung is scored by it here too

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


def _write() -> None:  # pragma: no cover - run once with the code before issue 28's fast paths
    SAVED.mkdir(parents=True, exist_ok=True)
    for name, cases in (("simulated", _simulated()),):
        arrays = {f"{k}|{n}": v for k, s, x, r in cases for n, v in _outputs(s, x, r).items()}
        np.savez_compressed(SAVED / f"{name}.npz", **arrays)  # type: ignore[arg-type]


if __name__ == "__main__" and "--write" in sys.argv:
    _write()
