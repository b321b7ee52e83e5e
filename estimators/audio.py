"""Audio input validation, reading, resampling and the paper's pre-processing.

Pre-processing follows Zhu et al. 2022 (section "Feature Extraction"): noise reduction by spectral
gating (Sainburg et al. 2020, the ``noisereduce`` package), then a zero-phase band-pass, 50-250 Hz for
heart and 200-1000 Hz for lung. Every recording is first resampled to one working rate
(:data:`WORKING_RATE` = 4000 Hz) with ``scipy.signal.resample_poly`` so that 2 kHz, 4 kHz and
44.1 kHz recordings all go through the same filters and features.
"""

from __future__ import annotations

from fractions import Fraction
from functools import lru_cache
from pathlib import Path

import numpy as np
import soundfile as sf
from scipy import fft as sp_fft
from scipy import signal

from auscultate.logs.vocabulary import Structure

__all__ = [
    "AudioError",
    "WORKING_RATE",
    "BANDS",
    "MIN_RATE",
    "MAX_RATE",
    "validate_audio",
    "read_wav",
    "to_working_rate",
    "bandpass",
    "denoise",
    "denoise_reference",
    "preprocess",
]


WORKING_RATE = 4000
"""Hz. Every recording is resampled to this rate before filtering and features."""
BANDS: dict[str, tuple[float, float]] = {"heart": (50.0, 250.0), "lung": (200.0, 1000.0)}
"""Band-pass edges (Hz) per structure, as in the paper."""
MIN_RATE = 1000
MAX_RATE = 192_000
NR_N_FFT = 256
"""noisereduce FFT size at 4 kHz (the default 1024 trips its 64 ms mask-smoothing check; PITFALLS.md)."""


class AudioError(ValueError):
    """The audio cannot be scored as given (stereo, NaN, empty, unsupported rate or format)."""


def validate_audio(audio: np.ndarray, sample_rate: int) -> np.ndarray:
    """Check ``audio`` and return it as a float64 mono 1-D array (integer PCM is scaled to [-1, 1]).

    Accepts shape ``(n,)`` or ``(n, 1)``. Raises :class:`AudioError` for stereo, empty, non-numeric,
    NaN/inf samples or a sample rate outside [1000, 192000] Hz.
    """
    if isinstance(sample_rate, bool) or not isinstance(sample_rate, int | np.integer):
        raise AudioError(f"sample_rate must be an integer number of Hz, got {sample_rate!r}")
    if not (MIN_RATE <= int(sample_rate) <= MAX_RATE):
        raise AudioError(f"sample_rate {sample_rate} Hz is unsupported; use {MIN_RATE}-{MAX_RATE} Hz")
    x = np.asarray(audio)
    if x.ndim == 2 and x.shape[1] == 1:
        x = x[:, 0]
    if x.ndim != 1:
        raise AudioError(f"audio must be mono (shape (n,) or (n, 1)), got shape {x.shape}; mix it down first")
    if x.size == 0:
        raise AudioError("audio is empty; record at least a few seconds")
    if np.issubdtype(x.dtype, np.integer):
        info = np.iinfo(x.dtype)
        x = x.astype(np.float64) / float(max(abs(info.min), info.max))
    elif np.issubdtype(x.dtype, np.floating):
        x = x.astype(np.float64)
    else:
        raise AudioError(f"audio dtype {x.dtype} is not numeric; pass float or integer PCM samples")
    if not np.all(np.isfinite(x)):
        raise AudioError("audio contains NaN or infinite samples; check the recorder")
    return x


def read_wav(path: Path) -> tuple[np.ndarray, int]:
    """Read a WAV (or any libsndfile format) as float64 mono; raise :class:`AudioError` on failure.

    Multi-channel files are rejected (the estimators score one chest piece at a time).
    """
    path = Path(path)
    if not path.is_file():
        raise AudioError(f"audio file {path} does not exist")
    try:
        data, rate = sf.read(str(path), dtype="float64", always_2d=True)
    except (RuntimeError, sf.LibsndfileError) as exc:
        raise AudioError(f"cannot read {path} as audio ({exc}); use a WAV/FLAC file") from exc
    if data.shape[1] != 1:
        raise AudioError(f"{path} has {data.shape[1]} channels; the estimators need mono audio")
    return data[:, 0], int(rate)


@lru_cache(maxsize=16)
def _resample_fir(up: int, down: int) -> np.ndarray:
    """The FIR that ``resample_poly`` designs by default (Kaiser beta 5, 10 zero crossings), cached."""
    max_rate = max(up, down)
    return np.asarray(signal.firwin(2 * 10 * max_rate + 1, 1.0 / max_rate, window=("kaiser", 5.0)))


def to_working_rate(x: np.ndarray, sample_rate: int, target: int = WORKING_RATE) -> np.ndarray:
    """Polyphase resampling (``scipy.signal.resample_poly``, Kaiser-windowed FIR) to ``target`` Hz.

    The default filter is designed once per rate pair and passed in (same output, ~2.5 ms less for
    10 s at 44.1 kHz).
    """
    if sample_rate == target:
        return x
    frac = Fraction(target, int(sample_rate)).limit_denominator(2000)
    up, down = frac.numerator, frac.denominator
    return np.asarray(signal.resample_poly(x, up, down, window=_resample_fir(up, down)))


_SOS_CACHE: dict[tuple[str, int], np.ndarray] = {}

try:  # the compiled kernel that scipy.signal.sosfilt calls (see _sosfilt_1d)
    from scipy.signal._sosfilt import _sosfilt as _SOSFILT
except ImportError:  # pragma: no cover - another SciPy layout: the public function
    _SOSFILT = None


_ZI_CACHE: dict[bytes, np.ndarray] = {}


def sosfiltfilt(sos: np.ndarray, x: np.ndarray, padlen: int | None = None) -> np.ndarray:
    """``scipy.signal.sosfiltfilt(sos, x, padlen=padlen)`` for a 1-D float array, bit for bit (a test
    checks it): odd extension, forward then backward ``sosfilt`` from the steady-state initial
    conditions, trimmed. The same steps in the same order, with ``sosfilt_zi(sos)`` cached per filter and
    without scipy's array-API wrappers, which cost more than the filtering on a 3 s window."""
    n_sections = sos.shape[0]
    if padlen is None:
        ntaps = 2 * n_sections + 1 - min(int((sos[:, 2] == 0).sum()), int((sos[:, 5] == 0).sum()))
        edge = 3 * ntaps
    else:
        edge = padlen
    if x.shape[-1] <= edge:
        raise ValueError(f"The length of the input vector x must be greater than padlen, which is {edge}.")
    key = sos.tobytes()
    zi = _ZI_CACHE.get(key)
    if zi is None:
        zi = _ZI_CACHE.setdefault(key, np.asarray(signal.sosfilt_zi(sos)).reshape(n_sections, 2))
    if edge > 0:
        ext = np.concatenate((2 * x[:1] - x[edge:0:-1], x, 2 * x[-1:] - x[-2 : -(edge + 2) : -1]))
    else:
        ext = x
    y = _sosfilt_1d(sos, ext, zi * ext[:1])
    y = _sosfilt_1d(sos, y[::-1], zi * y[-1:])
    y = y[::-1]
    return np.asarray(y[edge:-edge] if edge > 0 else y)


def _sosfilt_1d(sos: np.ndarray, x: np.ndarray, zi: np.ndarray) -> np.ndarray:
    """``scipy.signal.sosfilt(sos, x, zi=zi)[0]`` for float64 1-D ``x``, ``sos`` (n, 6) and ``zi`` (n, 2):
    the same compiled kernel on the same C-ordered copies, without the array-API and shape handling
    (~0.15 ms a call, 30-odd calls per heart score)."""
    if _SOSFILT is None or x.dtype != np.float64 or sos.dtype != np.float64 or zi.dtype != np.float64:
        return np.asarray(signal.sosfilt(sos, x, zi=zi)[0])
    xx = np.array(x.reshape(1, -1), np.float64, order="C")
    z = np.array(zi.reshape(1, sos.shape[0], 2), np.float64, order="C")
    _SOSFILT(sos, xx, z)
    return xx.reshape(-1)


def bandpass(x: np.ndarray, structure: Structure, fs: int = WORKING_RATE) -> np.ndarray:
    """Zero-phase (forward-backward, ``sosfiltfilt``) 4th-order Butterworth band-pass for the structure."""
    key = (structure, fs)
    sos = _SOS_CACHE.get(key)
    if sos is None:
        lo, hi = BANDS[structure]
        hi = min(hi, 0.45 * fs)
        sos = signal.butter(4, [lo, hi], btype="bandpass", fs=fs, output="sos")
        _SOS_CACHE[key] = sos
    padlen = min(3 * (2 * len(sos) + 1), x.size - 1)
    return sosfiltfilt(sos, x, padlen=max(padlen, 0))


def denoise_reference(x: np.ndarray, fs: int = WORKING_RATE) -> np.ndarray:
    """:func:`denoise` through ``noisereduce.reduce_noise`` itself (the reference that tests and
    ``bench estimators`` compare :func:`denoise` with)."""
    import noisereduce as nr  # local: keeps module import light

    if x.size < 4 * NR_N_FFT:
        return x
    return np.asarray(
        nr.reduce_noise(y=x, sr=fs, stationary=True, n_fft=NR_N_FFT, n_jobs=1, padding=4 * NR_N_FFT),
        dtype=np.float64,
    )


NR_CHUNK = 600_000
"""noisereduce's default chunk size (samples): longer recordings go through noisereduce itself."""


def denoise(x: np.ndarray, fs: int = WORKING_RATE) -> np.ndarray:
    """Spectral-gating noise reduction (Sainburg et al. 2020), as ``noisereduce.reduce_noise`` computes it.

    Stationary gating: the noise threshold per frequency is mean + 1.5 std of the recording's own
    short-time spectrum (in dB); bins under it are attenuated. ``n_fft = 256`` at 4 kHz (64 ms), and edge
    padding of 1024 samples instead of noisereduce's default 30000 (which triples the work on 10 s of
    audio; the output differs only within the first and last few frames).

    The output is :func:`denoise_reference`'s (``noisereduce.reduce_noise(stationary=True, ...)``) bit for
    bit (``tests/test_estimators_exact.py`` checks it on real and synthetic recordings), from the same
    SciPy and NumPy calls with two costs removed: the noise statistics come from the frames of the
    padded recording's STFT that are the unpadded recording's frames (noisereduce computes a second STFT
    for them), and the inverse STFT's overlap-add runs as four array additions, in the same order per
    sample as ``scipy.signal.istft``'s loop over the ~650 frames. A recording over noisereduce's chunk
    size (150 s at 4 kHz) goes through noisereduce itself.
    """
    if x.size < 4 * NR_N_FFT:
        return x
    if x.size > NR_CHUNK:
        return denoise_reference(x, fs)
    return _spectral_gate(np.asarray(x, dtype=np.float64), fs)


_GATE_CACHE: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _gate_constants(fs: int) -> tuple[np.ndarray, np.ndarray]:
    """``(mask smoothing filter, inverse-STFT window)`` as noisereduce and ``scipy.signal.istft`` make them."""
    got = _GATE_CACHE.get(fs)
    if got is None:
        import inspect

        from noisereduce.spectralgate.base import _smoothing_filter

        hop = NR_N_FFT // 4
        n_grad_freq = int(500 / (fs / (NR_N_FFT / 2)))  # freq_mask_smooth_hz = 500
        n_grad_time = int(50 / ((hop / fs) * 1000))  # time_mask_smooth_ms = 50
        if n_grad_freq < 1 or n_grad_time < 1 or (n_grad_freq == 1 and n_grad_time == 1):
            raise ValueError(f"no spectral-gate smoothing at {fs} Hz")  # never at the working rate
        window = inspect.signature(signal.istft).parameters["window"].default
        win = np.asarray(signal.get_window(window, NR_N_FFT))
        got = _GATE_CACHE.setdefault(fs, (_smoothing_filter(n_grad_freq, n_grad_time), win))
    return got


def _spectral_gate(x: np.ndarray, fs: int) -> np.ndarray:
    """noisereduce's ``SpectralGateStationary`` on one channel of at most :data:`NR_CHUNK` samples,
    padding ``4 * NR_N_FFT`` (see :func:`denoise`)."""
    smoothing, win = _gate_constants(fs)
    n_fft = NR_N_FFT
    hop = n_fft // 4
    pad = 4 * n_fft
    n = x.size
    sig = _stft(x, pad, _stft_window(n_fft), hop)
    # noisereduce's _amp_to_db (20 log10(|X| + eps), floored at each frequency's maximum - 80 dB) of the
    # padded recording's STFT and of the unpadded one's, whose frames are frames pad/hop onwards of the
    # padded one's (the same samples in each frame): noisereduce computes that STFT a second time
    db = 20 * np.log10(np.abs(sig) + np.finfo(np.float64).eps)
    noise_raw = db[:, pad // hop : pad // hop + n // hop + 1]
    noise_db = np.maximum(noise_raw, np.max(noise_raw, axis=-1, keepdims=True) - 80.0)
    thresh = np.mean(noise_db, axis=1) + np.std(noise_db, axis=1) * 1.5
    sig_db = np.maximum(db, np.max(db, axis=-1, keepdims=True) - 80.0)
    # the mask, prop_decrease = 1: noisereduce's mask * 1.0 + ones * 0.0 is the mask as 0.0 / 1.0
    mask = (sig_db > thresh[:, None]).astype(np.float64)
    mask = _fftconvolve_same(mask, smoothing)
    out = _istft(sig * mask, win, hop)
    den = np.zeros(n + 2 * pad)
    den[: out.size] = out
    return np.asarray(den[pad : pad + n], dtype=np.float64)


_STFT_WINDOW: dict[int, np.ndarray] = {}


def _stft_window(n: int) -> np.ndarray:
    """The window ``scipy.signal.stft`` uses by default for ``n``-sample frames, made once."""
    win = _STFT_WINDOW.get(n)
    if win is None:
        import inspect

        window = inspect.signature(signal.stft).parameters["window"].default
        win = _STFT_WINDOW.setdefault(n, np.asarray(signal.get_window(window, n)))
    return win


def _stft(x: np.ndarray, pad: int, win: np.ndarray, hop: int) -> np.ndarray:
    """``scipy.signal.stft(chunk, nfft=n, noverlap=n - hop, nperseg=n, padded=False)[2]`` of ``chunk`` =
    ``x`` with ``pad`` zeros each side, ``n = len(win)``, bit for bit and with the same memory layout:
    scipy's zero extension by ``n // 2`` (here written into one array with the padding), the frames
    every ``hop`` samples times the window, ``rfft``, times ``sqrt(1 / sum(win)^2)``, frequency first;
    without scipy's final copy of the result and its argument handling."""
    n = win.size
    ext = np.zeros(x.size + 2 * pad + 2 * (n // 2))
    ext[pad + n // 2 : pad + n // 2 + x.size] = x
    frames = np.lib.stride_tricks.sliding_window_view(ext, n)[::hop]
    res = sp_fft.rfft(win * frames, n=n)
    res *= np.sqrt(1.0 / win.sum() ** 2)
    return np.asarray(res.T)


_KERNEL_FFT: dict[tuple[bytes, tuple[int, ...], tuple[int, int]], np.ndarray] = {}


def _fftconvolve_same(a: np.ndarray, k: np.ndarray) -> np.ndarray:
    """``scipy.signal.fftconvolve(a, k, mode="same")`` for real 2-D ``a`` and a smaller real ``k``, bit for
    bit: the same ``rfftn`` / ``irfftn`` calls on the same padded shapes, with the kernel's transform made
    once per padded shape (the mask smoothing filter is fixed; scipy transforms it on every call)."""
    shape = [a.shape[i] + k.shape[i] - 1 for i in range(2)]
    fshape = [sp_fft.next_fast_len(n, True) for n in shape]
    key = (k.tobytes(), k.shape, (fshape[0], fshape[1]))
    sp2 = _KERNEL_FFT.get(key)
    if sp2 is None:
        if len(_KERNEL_FFT) > 64:
            _KERNEL_FFT.clear()
        sp2 = _KERNEL_FFT.setdefault(key, sp_fft.rfftn(k, fshape, axes=(0, 1)))
    ret = sp_fft.irfftn(sp_fft.rfftn(a, fshape, axes=(0, 1)) * sp2, fshape, axes=(0, 1))
    ret = ret[: shape[0], : shape[1]]
    start = [(shape[i] - a.shape[i]) // 2 for i in range(2)]  # scipy's _centered
    return np.array(ret[start[0] : start[0] + a.shape[0], start[1] : start[1] + a.shape[1]])


_ISTFT_NORM: dict[tuple[bytes, int, int], np.ndarray] = {}


def _istft(zxx: np.ndarray, win: np.ndarray, hop: int) -> np.ndarray:
    """``scipy.signal.istft(zxx, nfft=n, noverlap=n - hop, nperseg=n)[1]`` for a 2-D (freq, time) STFT of
    ``n = len(win)``-sample frames, with ``n`` a multiple of ``hop``: the same inverse FFT, window and
    normalisation; the overlap-add adds each frame's ``n / hop`` blocks as whole arrays, one block offset
    at a time from the last to the first, so that every output sample sums its frames in frame order
    from zero, as scipy's loop does."""
    nperseg = win.size
    zxx = np.asarray(zxx) + 0j
    nseg = zxx.shape[-1]
    xsubs = sp_fft.irfft(zxx, axis=-2, n=nperseg)[..., :nperseg, :]
    xsubs *= win.sum()
    r = nperseg // hop
    frames = (xsubs.T * win).reshape(nseg, r, hop)
    wsq = (win**2).reshape(r, hop)
    blocks = np.zeros((nseg + r - 1, hop), dtype=xsubs.dtype)
    for j in range(r - 1, -1, -1):  # block b gets frame b - j's block j: frames b-r+1, ..., b in order
        blocks[j : j + nseg] += frames[:, j, :]
    x = blocks.reshape(-1)[nperseg // 2 : -(nperseg // 2)]
    key = (win.tobytes(), hop, nseg)
    den = _ISTFT_NORM.get(key)
    if den is None:  # the window's squares summed the same way; it depends on the frame count only
        norm = np.zeros((nseg + r - 1, hop), dtype=xsubs.dtype)
        for j in range(r - 1, -1, -1):
            norm[j : j + nseg] += wsq[j]
        nrm = norm.reshape(-1)[nperseg // 2 : -(nperseg // 2)]
        den = np.where(nrm > 1e-10, nrm, 1.0)
        den.setflags(write=False)
        if len(_ISTFT_NORM) > 64:
            _ISTFT_NORM.clear()
        den = _ISTFT_NORM.setdefault(key, den)
    x = x / den
    return np.asarray(x.real)


def preprocess(x: np.ndarray, sample_rate: int, structure: Structure) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(raw, clean)`` at :data:`WORKING_RATE`: ``raw`` resampled with DC removed and scaled to
    unit RMS; ``clean = bandpass(denoise(raw))``, the paper's pre-processing.
    """
    raw = to_working_rate(x, sample_rate)
    raw = raw - float(np.mean(raw))
    rms = float(np.sqrt(np.mean(raw * raw)))
    if rms > 0:
        raw = raw / rms
    clean = bandpass(denoise(raw), structure)
    return raw, clean
