"""Synthetic test signals shared by the estimator tests."""

from __future__ import annotations

import numpy as np


def heart_like(seconds: float, fs: int, rng: np.random.Generator, noise: float = 0.05) -> np.ndarray:
    """A 75 bpm S1/S2-like signal: Gaussian-windowed 60 Hz and 90 Hz bursts, plus white noise."""
    t = np.arange(int(seconds * fs)) / fs
    ph = np.mod(t, 0.8)
    s = np.exp(-0.5 * ((ph - 0.05) / 0.02) ** 2) * np.sin(2 * np.pi * 60 * t)
    s += 0.7 * np.exp(-0.5 * ((ph - 0.35) / 0.015) ** 2) * np.sin(2 * np.pi * 90 * t)
    return 0.3 * s + noise * rng.standard_normal(t.size)
