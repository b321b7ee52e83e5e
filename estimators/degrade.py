"""Graded degradations of clean real recordings, for a continuous quality scale.

``degrade(x, fs, kind, level, rng, noise=...)`` returns the degraded signal; the training label is
``q = q0 * (1 - level)`` where ``q0`` is the clean source's quality. Kinds and how ``level`` in [0, 1]
sets their strength (chosen so that one level means about the same loss of audibility):

* ``noise``: additive *real* noise (another recording: lung sounds over heart, heart sounds over lung,
  or a PASCAL ``artifact`` recording), at target-to-noise ratio ``SNR = 20 - 40 * level`` dB.
* ``ambient``: additive pink noise, ``SNR = 20 - 40 * level`` dB.
* ``rub``: contact-rub bursts (band-limited 30-1500 Hz, 20-60 ms each, rate ``2 + 10 * level`` /s) at
  ``SNR = 20 - 40 * level`` dB.
* ``hum``: motor hum (50-120 Hz fundamental and harmonics), ``SNR = 20 - 40 * level`` dB.
* ``clip``: hard clipping at the ``1 - 0.25 * level`` quantile of ``|x|`` (``25 % * level`` of samples
  clipped; from 25 % on the estimator flags the recording ``clipped``).
* ``muffle``: low-pass at ``band_hi * (1 - 0.7 * level)`` Hz, then white noise at ``SNR = 20 - 40 * level``
  dB (a pressed-too-hard, muffled sound over the electronic noise floor).
* ``dropout``: ``level * 90 %`` of the recording replaced by near-silence in 0.2-1 s blocks.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from scipy import signal

__all__ = ["KINDS", "degrade", "recolor", "DegradeError"]

Kind = Literal["noise", "ambient", "rub", "hum", "clip", "muffle", "dropout"]
KINDS: tuple[str, ...] = ("noise", "ambient", "rub", "hum", "clip", "muffle", "dropout")


class DegradeError(ValueError):
    """Bad degradation request."""


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x * x))) if x.size else 0.0


def _add(x: np.ndarray, n: np.ndarray, snr_db: float) -> np.ndarray:
    rx, rn = _rms(x), _rms(n)
    if rn <= 0 or rx <= 0:
        return x
    return x + n * (rx / rn) * 10.0 ** (-snr_db / 20.0)


def _fit_len(n: np.ndarray, size: int, rng: np.random.Generator) -> np.ndarray:
    if n.size >= size:
        start = int(rng.integers(0, n.size - size + 1))
        return n[start : start + size]
    return np.tile(n, int(np.ceil(size / n.size)))[:size]


def recolor(x: np.ndarray, fs: int, rng: np.random.Generator, max_tilt: float = 0.5) -> np.ndarray:
    """Device augmentation: a random spectral tilt ``|H(f)| = (max(f, 20) / 300) ** a`` with
    ``a ~ U(-max_tilt, max_tilt)`` (+-3 dB/octave at 0.5), RMS kept. Different chest pieces and
    microphones colour the spectrum differently; training on recoloured copies keeps the model from
    reading the device instead of the quality. The label is not changed.
    """
    a = float(rng.uniform(-max_tilt, max_tilt))
    spec = np.fft.rfft(x)
    f = np.fft.rfftfreq(x.size, 1.0 / fs)
    y = np.fft.irfft(spec * (np.maximum(f, 20.0) / 300.0) ** a, x.size)
    ry = _rms(y)
    return y * (_rms(x) / ry) if ry > 0 else y


def degrade(
    x: np.ndarray,
    fs: int,
    kind: str,
    level: float,
    rng: np.random.Generator,
    noise: np.ndarray | None = None,
    band_hi: float = 250.0,
) -> np.ndarray:
    """Degrade ``x`` (float, at ``fs``) by ``kind`` at ``level`` in [0, 1]; see the module docstring."""
    if kind not in KINDS:
        raise DegradeError(f"unknown degradation {kind!r}; choose one of {', '.join(KINDS)}")
    if not 0.0 <= level <= 1.0:
        raise DegradeError(f"level must be in [0, 1], got {level}")
    x = np.asarray(x, dtype=float)
    n = x.size
    snr = 20.0 - 40.0 * level
    if kind == "noise":
        if noise is None or noise.size == 0:
            raise DegradeError("kind 'noise' needs a real noise recording (noise=...)")
        return _add(x, _fit_len(np.asarray(noise, dtype=float), n, rng), snr)
    if kind == "ambient":
        spec = np.fft.rfft(rng.standard_normal(n))
        f = np.arange(spec.size, dtype=float)
        f[0] = 1.0
        return _add(x, np.fft.irfft(spec / np.sqrt(f), n), snr)
    if kind == "rub":
        out = np.zeros(n)
        for _ in range(int(rng.poisson((2.0 + 10.0 * level) * n / fs))):
            d = int(fs * rng.uniform(0.02, 0.06))
            s = int(rng.integers(0, max(1, n - d)))
            out[s : s + d] += rng.standard_normal(d) * np.hanning(d) * rng.uniform(0.5, 1.5)
        out += 0.1 * rng.standard_normal(n)
        sos = signal.butter(2, [30.0, min(1500.0, 0.45 * fs)], btype="bandpass", fs=fs, output="sos")
        return _add(x, signal.sosfiltfilt(sos, out), snr)
    if kind == "hum":
        t = np.arange(n) / fs
        f0 = rng.uniform(50.0, 120.0)
        h = sum(
            (1.0 / k) * np.sin(2 * np.pi * k * f0 * t + rng.uniform(0, 2 * np.pi))
            for k in range(1, 6)
            if k * f0 < 0.45 * fs
        )
        return _add(x, np.asarray(h), snr)
    if kind == "clip":
        if level <= 0.0 or n == 0:
            return x
        thr = float(np.quantile(np.abs(x), 1.0 - 0.25 * level))
        return np.clip(x, -thr, thr) if thr > 0 else x
    if kind == "muffle":
        cut = max(20.0, band_hi * (1.0 - 0.7 * level))
        sos = signal.butter(4, min(cut, 0.45 * fs), btype="lowpass", fs=fs, output="sos")
        y = np.asarray(signal.sosfiltfilt(sos, x))
        y *= _rms(x) / max(_rms(y), 1e-12)
        return _add(y, rng.standard_normal(n), snr)
    # dropout
    y = x.copy()
    target = int(level * 0.9 * n)
    done = 0
    guard = 0
    mask = np.zeros(n, dtype=bool)
    while done < target and guard < 1000:
        guard += 1
        d = int(fs * rng.uniform(0.2, 1.0))
        s = int(rng.integers(0, max(1, n - d)))
        mask[s : s + d] = True
        done = int(mask.sum())
    y[mask] = 1e-4 * _rms(x) * rng.standard_normal(int(mask.sum()))
    return y
