"""Signal views of an exam's data for the viewers: colours for values, audio envelopes, spectrograms, WAV.

Pure functions of numpy arrays (no Rerun, no I/O); :mod:`auscultate.logs.rerun_view` draws with them.
"""

from __future__ import annotations

import io

import numpy as np

__all__ = ["ENVELOPE_HZ", "SPEC_NPERSEG", "audio_envelope", "colormap", "spectrogram_image", "wav_bytes"]

ENVELOPE_HZ = 500.0
"""Rate of the decimated audio envelope (min/max per block): 4 kHz audio -> blocks of 8 samples."""

SPEC_NPERSEG = 256
"""Spectrogram window (samples). At 4 kHz: 64 ms windows, 15.6 Hz bins, 50 % overlap."""

SPEC_DYNAMIC_RANGE_DB = 80.0
"""The spectrogram image shows ``[max - 80 dB, max]``."""


# ------------------------------------------------------------------------------------------ colours
# The 11 published stops of matplotlib's viridis colormap (van der Walt & Smith, 2015), interpolated
# linearly; written out so the sink needs no plotting library.
_VIRIDIS = np.array(
    [
        [0x44, 0x01, 0x54],
        [0x48, 0x24, 0x75],
        [0x41, 0x44, 0x87],
        [0x35, 0x5F, 0x8D],
        [0x2A, 0x78, 0x8E],
        [0x21, 0x91, 0x8C],
        [0x22, 0xA8, 0x84],
        [0x44, 0xBF, 0x70],
        [0x7A, 0xD1, 0x51],
        [0xBD, 0xDF, 0x26],
        [0xFD, 0xE7, 0x25],
    ],
    dtype=np.float64,
)
_VIRIDIS_X = np.linspace(0.0, 1.0, len(_VIRIDIS))


_LUT = np.stack([np.interp(np.linspace(0.0, 1.0, 256), _VIRIDIS_X, _VIRIDIS[:, c]) for c in range(3)], axis=1)
_LUT = np.vstack([_LUT.round().astype(np.uint8), np.full((1, 3), 128, dtype=np.uint8)])  # row 256: grey


def colormap(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Viridis RGB (uint8, shape ``values.shape + (3,)``) of ``t = clip((v - lo) / (hi - lo), 0, 1)``.

    Like matplotlib's colormaps, a 256-entry table: ``LUT[round(255 t)]``. Non-finite values map to grey.
    """
    v = np.asarray(values, dtype=np.float64)
    span = hi - lo if hi > lo else 1.0
    with np.errstate(invalid="ignore"):
        t = np.clip((v - lo) / span, 0.0, 1.0)
    idx = np.where(np.isfinite(v), np.rint(np.nan_to_num(t) * 255.0), 256).astype(np.intp)
    return _LUT[idx]



# -------------------------------------------------------------------------------------- audio views
def audio_envelope(
    samples: np.ndarray, sample_rate: int, rate_hz: float = ENVELOPE_HZ
) -> tuple[np.ndarray, np.ndarray]:
    """Min/max envelope: block size ``k = max(1, round(sample_rate / rate_hz))``.

    Returns ``(t_offset_s, minmax)`` with ``t_offset_s[i] = i * k / sample_rate`` (block start) and
    ``minmax[i] = (min, max)`` of block ``i`` (the last, partial block included).
    """
    x = np.asarray(samples, dtype=np.float32).ravel()
    k = max(1, int(round(sample_rate / rate_hz)))
    n = len(x)
    nb = -(-n // k)
    if n == 0:
        return np.zeros(0), np.zeros((0, 2))
    pad = nb * k - n
    if pad:
        x = np.concatenate([x, np.full(pad, x[-1], dtype=np.float32)])
    blocks = x.reshape(nb, k)
    mm = np.stack([blocks.min(axis=1), blocks.max(axis=1)], axis=1).astype(np.float64)
    return np.arange(nb) * (k / sample_rate), mm


def spectrogram_image(samples: np.ndarray, sample_rate: int, nperseg: int = SPEC_NPERSEG) -> np.ndarray:
    """Log-magnitude spectrogram as an RGB image (uint8, ``(freq_bins, frames, 3)``, low f at bottom).

    ``scipy.signal.spectrogram`` on float32 (Hann window, ``nperseg`` samples, 50 % overlap, PSD
    scaling, no detrending: a view, and 2-3x faster),
    ``S_dB = 10 log10(S + 1e-20)``, shown over ``[max(S_dB) - 80 dB, max(S_dB)]`` with viridis.
    """
    from scipy.signal import spectrogram  # lazy: 0.5-1 s of import that `--rerun none` never needs

    x = np.asarray(samples, dtype=np.float32).ravel()
    nps = int(min(nperseg, max(len(x), 1)))
    if len(x) < 2:
        return np.zeros((1, 1, 3), dtype=np.uint8)
    _, _, s = spectrogram(
        x, fs=float(sample_rate), window="hann", nperseg=nps, noverlap=nps // 2, detrend=False
    )
    db = 10.0 * np.log10(s.astype(np.float64) + 1e-20)
    top = float(db.max())
    return colormap(db[::-1], top - SPEC_DYNAMIC_RANGE_DB, top)


def wav_bytes(samples: np.ndarray, sample_rate: int) -> bytes:
    """16-bit PCM WAV of ``clip(samples, -1, 1)`` (libsndfile through ``soundfile``)."""
    import soundfile as sf  # lazy, like scipy above

    buf = io.BytesIO()
    x = np.clip(np.asarray(samples, dtype=np.float32).ravel(), -1.0, 1.0)
    sf.write(buf, x, int(sample_rate), format="WAV", subtype="PCM_16")
    return buf.getvalue()

