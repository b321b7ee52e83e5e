"""Sound-quality features (signal quality indices, SQIs) for heart and lung recordings.

Our own implementation of the feature families that Grooby et al. 2021 ("Real-time multi-level neonatal
heart and lung sound quality assessment for telehealth applications", arXiv 2020; their MATLAB code
``get_all_SQIs.m`` in GitHub ``egrooby-monash/Heart-and-Lung-Signal-Quality-Estimation``) compute, plus
established heart-sound quality indices. Each feature below names its formula and source.

Notation: ``x`` is the recording at the working rate ``fs`` (4 kHz), DC removed, unit RMS (the
*raw* signal); ``y`` is the paper's pre-processed signal (spectral-gating denoise + band-pass);
``e`` is the homomorphic envelope of ``y`` (Schmidt et al. 2010, Springer et al. 2016):
``e = exp(LP_8Hz(log|H(y)|))`` with ``H`` the analytic signal, sampled at ``FE = 50`` Hz and
z-normalised; ``r(k)`` is the normalised autocorrelation of ``e`` (``r(0) = 1``).

The hot path is numpy/scipy only (no librosa, no numba JIT) so that one 10 s recording scores in a
few tens of milliseconds.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from scipy import fft as sp_fft
from scipy import ndimage, signal

from auscultate.logs.vocabulary import Structure

from .audio import sosfiltfilt

__all__ = [
    "FEATURE_NAMES",
    "FE",
    "LUNG_DETECTORS",
    "extract_features",
    "sample_entropy",
    "clip_fraction",
]


FE = 50
"""Hz, sampling rate of the envelope used for periodicity features."""

FEATURE_NAMES: tuple[str, ...] = (
    "kurtosis",
    "skewness",
    "zcr",
    "hjorth_mobility",
    "hjorth_complexity",
    "env_sampen",
    "acf_max_heart",
    "acf_prom_heart",
    "periodicity_heart",
    "svd_heart",
    "acf_max_lung",
    "periodicity_lung",
    "acf_sampen",
    "sdr_heart",
    "sdr_lung",
    "inband_frac",
    "low_frac",
    "high_frac",
    "heart_contamination",
    "spectral_flatness",
    "spectral_centroid",
    "denoise_retained",
    "energy_peak_ratio",
    "env_cv",
    "clip_frac",
    "dropout_frac",
    "band_0_25",
    "band_25_50",
    "band_50_100",
    "band_100_200",
    "band_200_400",
    "band_400_800",
    "band_800_1600",
    "cep_1",
    "cep_2",
    "cep_3",
    "cep_4",
    "cep_5",
    "cep_6",
    "hf_burst",
    "hf_nonstationarity",
    "raw_periodicity_heart",
    "floor_250_400",
    "floor_400_600",
    "floor_600_1000",
    "floor_1000_2000",
    "frame_energy_std",
    "frame_energy_burst",
    "inband_depth",
    "inband_snr_est",
    "inband_mod_breath",
    "tonal_prom",
    "tonal_share",
    "seg_periodicity_min",
    "seg_periodicity_med",
    "seg_periodic_share",
    "beat_regularity",
    "env_peak_interval_cv",
    "hf_burst_share",
    "hi_band_loss",
    "lost_frac",
    *(f"bandper_{b}_hr" for b in ("25_100", "100_200", "200_400", "400_800", "800_1600")),
    *(f"bandper_{b}_max" for b in ("25_100", "100_200", "200_400", "400_800", "800_1600")),
    "sync_200_400",
    "sync_800_1600",
    "hf_at_beats_excess",
    "hf_at_beats",
    "hf_lf_corr",
    "hf_kurtosis",
    "hf_click_rate",
    "hf_q95_spread",
    "mid_q95_spread",
    "lf_q95_spread",
    "hf_lf_peak99",
    "hf_peak_ratio_800_1600",
    "hf_peak_ratio_500_1000",
    "st_periodicity_hr",
    "st_periodicity_hi",
    "st_periodicity_mid",
    "st_periodicity_best",
)
"""Feature order of the model's input vector."""

LUNG_DETECTORS: tuple[str, ...] = (
    "clip_frac",
    "dropout_frac",
    "tonal_prom",
    "tonal_share",
    "hf_burst",
    "hf_burst_share",
    "frame_energy_burst",
    "floor_250_400",
    "floor_400_600",
    "floor_600_1000",
    "spectral_flatness",
    "inband_snr_est",
    "inband_depth",
    "denoise_retained",
    "kurtosis",
    "hi_band_loss",
    "energy_peak_ratio",
    "lost_frac",
    "bandper_25_100_hr",
    "bandper_25_100_max",
    "bandper_100_200_hr",
    "bandper_100_200_max",
)
"""The lung model's inputs (``--features detectors``): the level detectors of the degradations (clipping,
dropout, hum lines, rub/handling bursts, noise floor, in-band SNR and depth, muffling tilt, and heart
sounds leaking in: the periodicity of the 25-100 and 100-200 Hz envelopes at the heart cycle), without the
absolute spectral-shape features (band shares, cepstrum, centroid, out-of-band fractions). Those differ
more between the 5 ICBHI patients' chest pieces than between quality levels and made the lung model
read the device; with this subset leave-one-patient-out MAE fell from 0.12 to about 0.08-0.10 in
fixed-model experiments (``models/STUDIES_lung.md``). The four heart-leak detectors lowered the fixed-model mean of
the five leave-one-patient-out folds from 0.081 to 0.075 (real heart sounds over lung: 0.139 -> 0.120).
"""

# heart rate range (bpm) and respiratory rate range (breaths/min) searched in the autocorrelation
HR_RANGE = (40.0, 200.0)
RR_RANGE = (8.0, 40.0)


def clip_fraction(x: np.ndarray) -> float:
    """Fraction of samples sitting at the recording's peak magnitude (within 0.2 %); 0 if under 3 do.

    After Grooby's ``detect_clipping.m`` (clipping shows as many samples at the rail); a clean
    recording has one or two samples at its peak and scores 0.
    """
    a = np.abs(x)
    peak = float(a.max()) if a.size else 0.0
    if peak <= 0:
        return 0.0
    n_at = int(np.count_nonzero(a >= 0.998 * peak))
    return float(n_at) / max(1, a.size) if n_at >= 3 else 0.0


def sample_entropy(u: np.ndarray, m: int = 2, r: float = 0.2) -> float:
    """Sample entropy ``SampEn(m, r) = -ln(A / B)`` (Richman and Moorman 2000).

    ``B`` counts template pairs of length ``m`` within Chebyshev distance ``r * std(u)`` (self-matches
    excluded) and ``A`` the same for length ``m + 1``. Vectorised O(N^2) for N <= 600 samples; returns
    ``ln(N)`` (an upper bound) when no matches of length ``m + 1`` exist.
    """
    u = np.asarray(u, dtype=float)
    n = u.size
    if n <= m + 2:
        return 0.0
    tol = r * float(np.std(u))
    if tol <= 0:
        return 0.0
    k = n - m  # templates of length m whose (m+1)-extension exists
    d_m = np.abs(u[:k, None] - u[None, :k])
    for j in range(1, m):
        np.maximum(d_m, np.abs(u[j : j + k, None] - u[None, j : j + k]), out=d_m)
    d_m1 = np.maximum(d_m, np.abs(u[m : m + k, None] - u[None, m : m + k]))
    b = (np.count_nonzero(d_m <= tol) - k) / 2
    a = (np.count_nonzero(d_m1 <= tol) - k) / 2
    if a <= 0 or b <= 0:
        return float(np.log(n))
    return float(-np.log(a / b))


def _central_moments(a: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """``(mean, m2, a - mean)`` as ``scipy.stats`` computes them (mean with ``keepdims``)."""
    mean = np.mean(a, keepdims=True)
    d = a - mean
    return mean, float(np.mean(d**2)), d


def _kurtosis(a: np.ndarray) -> float:
    """``scipy.stats.kurtosis(a, fisher=True, bias=True)`` of a 1-D array, the same arithmetic in the
    same order (so bit-identical; a test checks it) without its array-API and nan-policy wrappers, which
    cost ~0.3 ms a call here against ~0.03 ms for the arithmetic."""
    mean, m2, d = _central_moments(a)
    if m2 <= (np.finfo(float).eps * float(mean[0])) ** 2:
        return float("nan")
    return float(np.mean((d**2) ** 2) / m2**2.0) - 3.0


def _skew(a: np.ndarray) -> float:
    """``scipy.stats.skew(a, bias=True)`` of a 1-D array, bit-identical (see :func:`_kurtosis`)."""
    mean, m2, d = _central_moments(a)
    if m2 <= (np.finfo(float).eps * float(mean[0])) ** 2:
        return float("nan")
    s = d**2
    s *= d
    return float(np.mean(s) / m2**1.5)


class _SortedFast:
    """A 1-D float array sorted once, with numpy's default (linear) ``quantile``/``percentile`` and ``median``
    of it bit for bit (the same sorted values, the same interpolation arithmetic: ``a + (b - a) g``, or
    ``b - (b - a)(1 - g)`` when ``g >= 0.5``, both neighbours the last value with ``g = v + 1`` at the top;
    a middle pair's mean as ``(a + b) / 2``), without numpy's per-call set-up (~40 us a call, 20-odd calls
    per feature vector). An empty array, or one holding a NaN or a zero (where ``-0.0`` and ``0.0`` may
    sort apart from how numpy's partition leaves them), goes to numpy's own functions.
    ``tests/test_estimators_exact.py`` checks it against numpy."""

    __slots__ = ("a", "s", "n", "numpy")

    def __init__(self, a: np.ndarray) -> None:
        self.a = np.asarray(a, dtype=np.float64)
        self.s = np.sort(self.a, axis=None)
        self.n = int(self.s.size)
        self.numpy = bool(self.n == 0 or np.isnan(self.s[-1]) or np.any(self.s == 0.0))

    def q(self, q: float) -> float:
        """``float(np.quantile(a, q))``."""
        if self.numpy:
            return float(np.quantile(self.a, q))
        n, s = self.n, self.s
        v = (n - 1) * q
        if v >= n - 1:  # numpy: both neighbours the last value, weight v - (-1)
            lo = hi = float(s[-1])
            g = v + 1
        else:
            j = int(np.floor(v))
            g = v - j
            lo, hi = float(s[j]), float(s[j + 1])
        d = hi - lo
        return hi - d * (1 - g) if g >= 0.5 else lo + d * g

    def p(self, pct: float) -> float:
        """``float(np.percentile(a, pct))``."""
        return float(np.percentile(self.a, pct)) if self.numpy else self.q(pct / 100)

    def median(self) -> float:
        """``float(np.median(a))``."""
        if self.numpy:
            return float(np.median(self.a))
        n, s = self.n, self.s
        h = n // 2
        return float(s[h]) if n % 2 else (float(s[h - 1]) + float(s[h])) / 2.0


class _NumpyQuantiles:
    """:class:`_SortedFast`'s interface by numpy's own functions (the reference that tests and the benchmark
    compare it with, :func:`auscultate.estimators.core.reference_path`)."""

    def __init__(self, a: np.ndarray) -> None:
        self.a = a

    def q(self, q: float) -> float:
        return float(np.quantile(self.a, q))

    def p(self, pct: float) -> float:
        return float(np.percentile(self.a, pct))

    def median(self) -> float:
        return float(np.median(self.a))


_Sorted: type[_SortedFast] | type[_NumpyQuantiles] = _SortedFast
"""What the features sort and take quantiles with (:class:`_NumpyQuantiles` inside ``reference_path``)."""

_LP_ENV = signal.butter(2, 8.0, btype="lowpass", fs=4000, output="sos")


def _hilbert(x: np.ndarray, n: int) -> np.ndarray:
    """``scipy.signal.hilbert(x, N=n)`` of a real 1-D array: the same ``fft``, the same in-place doubling
    and zeroing of the spectrum, the same ``ifft``, without its array-API wrapper."""
    xf = sp_fft.fft(x, n)
    if n % 2 == 0:
        xf[1 : n // 2] *= 2.0
        xf[n // 2 + 1 : n] = 0.0
    else:
        xf[1 : (n + 1) // 2] *= 2.0
        xf[(n + 1) // 2 : n] = 0.0
    return np.asarray(sp_fft.ifft(xf))


def _scipy_hilbert(x: np.ndarray, n: int) -> np.ndarray:
    """``scipy.signal.hilbert`` itself (the reference for :func:`_hilbert`)."""
    return np.asarray(signal.hilbert(x, N=n))


def _envelope(y: np.ndarray, fs: int) -> np.ndarray:
    """Homomorphic envelope at :data:`FE` Hz, z-normalised (Schmidt et al. 2010)."""
    h = np.abs(_hilbert(y, sp_fft.next_fast_len(y.size))[: y.size])
    lp = _LP_ENV if fs == 4000 else signal.butter(2, 8.0, btype="lowpass", fs=fs, output="sos")
    env = np.exp(sosfiltfilt(lp, np.log(h + 1e-10 * (1.0 + float(h.max())))))
    step = fs // FE
    env = env[: (env.size // step) * step].reshape(-1, step).mean(axis=1)
    sd = float(np.std(env))
    return (env - env.mean()) / sd if sd > 0 else env - env.mean()


def _autocorr(e: np.ndarray) -> np.ndarray:
    """Normalised (biased) autocorrelation ``r(k) = sum_t e_t e_{t+k} / sum_t e_t^2`` via FFT."""
    n = e.size
    f = np.fft.rfft(e, 2 * sp_fft.next_fast_len(n))
    ac = np.fft.irfft(f * np.conj(f))[:n]
    return ac / ac[0] if ac[0] > 0 else np.zeros(n)


def _acf_peak(
    ac: np.ndarray, rate_range: tuple[float, float], prominence: bool = True
) -> tuple[float, float, float, int]:
    """Max autocorrelation peak in the lag window of a rate range (Springer et al. 2016 mSQI).

    Returns ``(max r(k) over k in [60/max_rate, 60/min_rate] s, its prominence, degree of
    periodicity, lag)``. The degree of periodicity is the peak-to-valley height
    ``r(k*) - min_{0<k<k*} r(k)`` (after Li et al. 2011 "best subsequence selection ... degree of sound
    periodicity", Grooby's ``getDegree_cycle``). With ``prominence=False`` the prominence is not computed
    (returned as 0.0; the other values are the same).
    """
    lo = int(round(60.0 / rate_range[1] * FE))
    hi = min(int(round(60.0 / rate_range[0] * FE)), ac.size - 1)
    if hi <= lo + 1:
        return 0.0, 0.0, 0.0, 0
    seg = ac[lo : hi + 1]
    k = int(np.argmax(seg)) + lo
    peak = float(ac[k])
    valley = float(np.min(ac[1 : k + 1])) if k > 1 else peak
    prom = 0.0
    if prominence:
        peaks, props = signal.find_peaks(ac[: hi + 2], prominence=0.0)
        hit = np.nonzero(peaks == k)[0]
        if hit.size:
            prom = float(props["prominences"][hit[0]])
    return peak, prom, peak - valley, k


def _svd_score(e: np.ndarray, lag: int) -> float:
    """SVD periodicity score (Kumar et al. 2011, Springer et al. 2016): stack consecutive envelope
    segments of one cycle length ``lag`` as rows; return ``s1 / sum(s)`` of the singular values.
    A periodic envelope gives rank-1 rows (score near 1); noise spreads energy (score near 1/rows).
    """
    if lag < 2:
        return 0.0
    rows = e.size // lag
    if rows < 2:
        return 0.0
    mtx = e[: rows * lag].reshape(rows, lag)
    s = np.linalg.svd(mtx, compute_uv=False)
    tot = float(s.sum())
    return float(s[0] / tot) if tot > 0 else 0.0


_LP_400 = signal.butter(2, 400.0, btype="lowpass", fs=4000, output="sos")


def _smooth(x: np.ndarray, fs: int) -> np.ndarray:
    """Zero-phase 400 Hz low-pass (so ``x - _smooth(x)`` keeps what lies above about 400 Hz)."""
    sos = _LP_400 if fs == 4000 else signal.butter(2, 400.0, btype="lowpass", fs=fs, output="sos")
    return sosfiltfilt(sos, x)


def _welch(x: np.ndarray, fs: int, nperseg: int = 512) -> tuple[np.ndarray, np.ndarray]:
    """Welch PSD (Hann window, 50 % overlap, per-segment mean removed), as ``scipy.signal.welch`` with
    its defaults but vectorised with numpy (scipy's per-segment detrend loop costs ~10 ms here)."""
    if x.size < nperseg:
        nperseg = max(8, x.size)
    win = _window("scipy-hann", nperseg)
    frames = np.lib.stride_tricks.sliding_window_view(x, nperseg)[:: nperseg // 2]
    frames = (frames - frames.mean(axis=1, keepdims=True)) * win
    spec = np.abs(np.fft.rfft(frames, axis=1)) ** 2
    p = spec.mean(axis=0) / (fs * float((win * win).sum()))
    p[1:-1] *= 2.0
    return np.fft.rfftfreq(nperseg, 1.0 / fs), p


@lru_cache(maxsize=32)
def _window(kind: str, n: int) -> np.ndarray:
    """``scipy.signal.get_window("hann", n)`` (periodic) or ``np.hanning(n)`` (symmetric), made once per
    length (read-only)."""
    w = np.asarray(signal.get_window("hann", n) if kind == "scipy-hann" else np.hanning(n))
    w.setflags(write=False)
    return w


def _band_power(f: np.ndarray, p: np.ndarray, lo: float, hi: float) -> float:
    sel = (f >= lo) & (f < hi)
    return float(p[sel].sum())


def extract_features(
    raw: np.ndarray,
    clean: np.ndarray,
    structure: Structure,
    fs: int = 4000,
    original: np.ndarray | None = None,
) -> np.ndarray:
    """Feature vector (order :data:`FEATURE_NAMES`) from ``raw`` and pre-processed ``clean`` signals.

    ``original`` (the recording at its own sample rate) is used for ``clip_frac``, since resampling
    smears clipped plateaus; without it ``raw`` is used.

    Formulas and sources:

    * ``kurtosis``, ``skewness``: Fisher kurtosis and skewness of ``y`` (Springer et al. 2016: heart
      sounds are impulsive, so clean PCGs have high kurtosis; Grooby ``get_kurtosis_score``).
    * ``zcr``: zero-crossing rate of ``y`` per sample (Grooby ``get_zrc``).
    * ``hjorth_mobility`` ``sqrt(var(y')/var(y))`` and ``hjorth_complexity``
      ``mobility(y')/mobility(y)`` (Hjorth 1970; Springer 2016 uses Hjorth activity).
    * ``env_sampen``: SampEn(2, 0.2) of ``e`` decimated to 25 Hz (first 12 s) (Grooby ``audio_se`` computes SampEn
      of the recording resampled to 30 Hz; Shi et al. 2021 use m=2, r=0.2).
    * ``acf_max_heart``, ``acf_prom_heart``, ``periodicity_heart``: max peak of ``r(k)`` for heart
      rates 40-200 bpm, its prominence, degree of periodicity (Springer 2016; Grooby
      ``get_max_peak_in_autocorrelation``, ``getDegree_cycle``).
    * ``svd_heart``: SVD periodicity score at that cycle length (Kumar 2011; Grooby ``get_SVD_score``).
    * ``acf_max_lung``, ``periodicity_lung``: the same over respiratory rates 8-40 /min.
    * ``acf_sampen``: SampEn(2, 0.2) of ``r(k)`` truncated to 2 s (Grooby ``trunc_autocorr_se6``).
    * ``sdr_heart``: ``log10(P[20,150) / P[150,600))`` of the raw Welch PSD (512-sample Hann segments) (Springer 2016
      "signal-to-noise" PSD ratio; Grooby ``power_sdr1_heart``); ``sdr_lung``:
      ``log10(P[100,700) / P[700,1000))`` (Grooby ``power_sdr1_lung``).
    * ``inband_frac``: share of raw power inside the structure's band (50-250 or 200-1000 Hz);
      ``low_frac`` below 50 Hz (rub, motion); ``high_frac`` above 1000 Hz (hiss, friction).
    * ``heart_contamination``: ``log10(P[50,200) / P[200,1000))`` of the raw PSD (Grooby
      ``get_heart_contamination``: heart sounds masking lung sounds).
    * ``spectral_flatness``: geometric over arithmetic mean of the raw PSD in the band (Wiener entropy;
      white noise gives 1, tonal or structured sound gives values near 0).
    * ``spectral_centroid``: ``sum f P(f) / sum P(f)`` in kHz over 0-2 kHz.
    * ``denoise_retained``: ``rms(y) / rms(BP(x))``, the share of in-band energy the spectral gate kept
      (stationary noise is gated away, so a noisy recording keeps little).
    * ``energy_peak_ratio``: ``log10`` of the 95th over the 50th percentile of 20 ms frame energies of
      ``y`` (energy-based SQI: clear heart sounds are bursts over quiet diastole).
    * ``env_cv``: coefficient of variation of the (non-normalised) envelope of ``y``.
    * ``clip_frac``: :func:`clip_fraction` of ``original`` (clipping, Grooby ``detect_clipping``).
    * ``dropout_frac``: share of 20 ms frames of ``raw`` with RMS under 1 % of the 95th percentile
      frame RMS (dropouts, lost contact). The reference is the 95th percentile, not the median, so that a
      recording that is mostly dropout still scores high (with a median reference it scored near 0).
    * ``lost_frac``: ``min(1, max(clip_frac / 0.25, dropout_frac))``, the share of the recording lost
      to clipping or dropout, clipping scaled by the 25 % at which :mod:`auscultate.estimators.core` flags a
      recording ``clipped`` (a combined usable-signal detector; with it the fixed-model experiments'
      grouped-CV MAE fell by 0.005 for heart and lung, and by 0.02 on lung clip/dropout copies).
    * Later features (``tonal_*``, ``seg_*``, ``beat_regularity``, ``env_peak_interval_cv``,
      ``hf_burst_share``, ``hi_band_loss``): see :func:`_extra_features`; the beat-synchrony and
      transient features (``bandper_*``, ``sync_*``, ``hf_*`` of the short-time spectrum,
      ``st_periodicity_*``): see :func:`_beat_sync_features`.
    """
    x = raw
    y = clean
    n = y.size
    out = np.zeros(len(FEATURE_NAMES))
    sd_y = float(np.std(y))
    if n < 16 or sd_y <= 0:
        return out
    feats: dict[str, float] = {}
    yz = y / sd_y
    feats["kurtosis"] = float(np.log1p(max(_kurtosis(yz) + 3.0, 0.0)))
    feats["skewness"] = _skew(yz)
    feats["zcr"] = float(np.count_nonzero(np.diff(np.signbit(y)))) / n
    dy = np.diff(y)
    ddy = np.diff(dy)
    mob = float(np.std(dy) / sd_y)
    mob_d = float(np.std(ddy) / np.std(dy)) if np.std(dy) > 0 else 0.0
    feats["hjorth_mobility"] = mob
    feats["hjorth_complexity"] = mob_d / mob if mob > 0 else 0.0

    e = _envelope(y, fs)
    feats["env_sampen"] = sample_entropy(e[::2][:300], 2, 0.2)
    ac = _autocorr(e)
    pk, prom, per, lag = _acf_peak(ac, HR_RANGE)
    feats["acf_max_heart"], feats["acf_prom_heart"], feats["periodicity_heart"] = pk, prom, per
    feats["svd_heart"] = _svd_score(e, lag)
    pk_l, _, per_l, _ = _acf_peak(ac, RR_RANGE, prominence=False)
    feats["acf_max_lung"], feats["periodicity_lung"] = pk_l, per_l
    feats["acf_sampen"] = sample_entropy(ac[: 2 * FE], 2, 0.2)

    f, p = _welch(x, fs)
    tot = float(p.sum()) + 1e-20
    eps = 1e-12 * tot
    feats["sdr_heart"] = float(
        np.log10((_band_power(f, p, 20, 150) + eps) / (_band_power(f, p, 150, 600) + eps))
    )
    feats["sdr_lung"] = float(
        np.log10((_band_power(f, p, 100, 700) + eps) / (_band_power(f, p, 700, 1000) + eps))
    )
    lo, hi = (50.0, 250.0) if structure == "heart" else (200.0, 1000.0)
    feats["inband_frac"] = _band_power(f, p, lo, hi) / tot
    feats["low_frac"] = _band_power(f, p, 0, 50) / tot
    feats["high_frac"] = _band_power(f, p, 1000, fs / 2 + 1) / tot
    feats["heart_contamination"] = float(
        np.log10((_band_power(f, p, 50, 200) + eps) / (_band_power(f, p, 200, 1000) + eps))
    )
    band = p[(f >= lo) & (f < hi)] + eps
    feats["spectral_flatness"] = float(np.exp(np.mean(np.log(band))) / np.mean(band))
    sel = f <= 2000
    feats["spectral_centroid"] = float((f[sel] * p[sel]).sum() / (p[sel].sum() + 1e-20)) / 1000.0

    from .audio import bandpass  # local import to avoid a cycle at module import

    bx = bandpass(x, structure, fs)
    rb = float(np.std(bx))
    feats["denoise_retained"] = sd_y / rb if rb > 0 else 0.0
    step = fs // 50
    nfr = n // step
    fr = (y[: nfr * step].reshape(nfr, step) ** 2).mean(axis=1) if nfr else np.zeros(1)
    sfr = _Sorted(fr)
    p50 = sfr.p(50)
    feats["energy_peak_ratio"] = float(np.log10((sfr.p(95) + 1e-20) / (p50 + 1e-20)))
    env_raw = np.sqrt(fr)
    feats["env_cv"] = float(np.std(env_raw) / (np.mean(env_raw) + 1e-20))
    feats["clip_frac"] = clip_fraction(x if original is None else original)
    nfx = x.size // step
    frx = np.sqrt((x[: nfx * step].reshape(nfx, step) ** 2).mean(axis=1)) if nfx else np.zeros(1)
    ref = _Sorted(frx).p(95)
    feats["dropout_frac"] = float(np.mean(frx < 0.01 * ref)) if ref > 0 else 1.0
    feats["lost_frac"] = min(1.0, max(feats["clip_frac"] / 0.25, feats["dropout_frac"]))

    # coarse spectral shape of the raw recording: log10 share of power per octave-ish band
    for a, b in ((0, 25), (25, 50), (50, 100), (100, 200), (200, 400), (400, 800), (800, 1600)):
        feats[f"band_{a}_{b}"] = float(np.log10((_band_power(f, p, a, b) + eps) / tot))
    # cepstrum of the Welch PSD over 0-2 kHz (DCT-II of log power), after the MFCC/LPC families
    logp = np.log(p[f <= 2000] + eps)
    cep = sp_fft.dct(logp - logp.mean(), type=2, norm="ortho")
    for k in range(1, 7):
        feats[f"cep_{k}"] = float(cep[k]) / np.sqrt(logp.size)
    # transients outside the target band: 100 ms frame energies of raw above 400 Hz
    hp = x - _smooth(x, fs)
    step10 = fs // 10
    nf = hp.size // step10
    hf_le = None
    if nf >= 3:
        le = np.log10((hp[: nf * step10].reshape(nf, step10) ** 2).mean(axis=1) + 1e-12)
        hf_le = (le, _Sorted(le).median())
        feats["hf_burst"] = float(np.max(le)) - hf_le[1]
        feats["hf_nonstationarity"] = float(np.std(le))
    # per-frame (100 ms, hop 50 ms) spectral shares: the noise floor (10th percentile over frames of the
    # log10 share of a band) and the spread of frame energy
    nper, hop = fs // 10, fs // 20
    if x.size >= nper:
        frames = np.lib.stride_tricks.sliding_window_view(x, nper)[::hop] * _window("numpy-hanning", nper)
        pw = np.abs(np.fft.rfft(frames, axis=1).T) ** 2
    else:
        pw = np.zeros((nper // 2 + 1, 1))
    fr_f = np.fft.rfftfreq(nper, 1.0 / fs)
    tot_fr = pw.sum(axis=0) + 1e-20
    for a, b in ((250, 400), (400, 600), (600, 1000), (1000, 2000)):
        share = np.log10(pw[(fr_f >= a) & (fr_f < b)].sum(axis=0) / tot_fr + 1e-9)
        feats[f"floor_{a}_{b}"] = _Sorted(share).p(10) if share.size else 0.0
    inb = np.log10(pw[(fr_f >= lo) & (fr_f < hi)].sum(axis=0) + 1e-20)
    if inb.size >= 3:
        sinb = _Sorted(inb)
        p10, p90 = sinb.p(10), sinb.p(90)
        feats["inband_depth"] = p90 - p10
        feats["inband_snr_est"] = float(np.log10(np.mean(10.0**inb) + 1e-20) - p10)
        lin = 10.0 ** (inb - inb.max())
        spec_m = np.abs(np.fft.rfft(lin - lin.mean())) ** 2
        fm = np.fft.rfftfreq(lin.size, hop / fs)
        feats["inband_mod_breath"] = float(
            spec_m[(fm >= 0.1) & (fm < 1.0)].sum() / (spec_m[fm > 0].sum() + 1e-20)
        )
    lt = np.log10(tot_fr)
    if lt.size >= 3:
        feats["frame_energy_std"] = float(np.std(lt))
        slt = _Sorted(lt)
        feats["frame_energy_burst"] = slt.p(95) - slt.p(50)
    er = _envelope(bx, fs)
    feats["raw_periodicity_heart"] = _acf_peak(_autocorr(er), HR_RANGE, prominence=False)[2]
    feats.update(_extra_features(x, e, lag, fs, structure, hp, (f, p), hf_le))
    feats.update(_beat_sync_features(x, fs))

    vals = [feats.get(name, 0.0) for name in FEATURE_NAMES]
    return np.array([v if math.isfinite(v) else 0.0 for v in vals], dtype=np.float64)


def _tonal_lines(x: np.ndarray, fs: int, lo: float = 40.0, hi: float = 1000.0) -> tuple[float, float]:
    """``(tonal_prom, tonal_share)`` of ``x`` from a fine Welch PSD (2048-sample Hann, ~2 Hz bins).

    Baseline ``B(f)``: running median of the PSD over +-25 Hz. ``tonal_prom = max_f log10(P(f) / B(f))``
    over ``lo <= f < hi`` (a spectral peak-to-local-median ratio, the usual way to find narrow tonal
    lines in a PSD; our own design for this project, not one of Grooby's SQIs);
    ``tonal_share = log10(sum_{f: P(f) > 4 B(f), lo <= f < 2 kHz} (P(f) - B(f)) / sum_f P(f) + 1e-9)``: the
    log share of power in narrow lines (motor or mains hum; about ``-SNR/10`` for a hum at ``SNR`` dB).
    """
    nper = 2048 if x.size >= 2048 else max(64, 1 << int(np.log2(max(x.size, 64))))
    f, p = _welch(x, fs, nperseg=nper)
    df = f[1] - f[0]
    half = max(2, int(round(25.0 / df)))
    # running median over 2 half + 1 bins, edges repeated (an odd count: the middle value, so the same as
    # np.median over an edge-padded sliding window, 15x faster)
    base = ndimage.median_filter(p, size=2 * half + 1, mode="nearest") + 1e-30
    sel = (f >= lo) & (f < hi)
    if not sel.any():
        return 0.0, -9.0
    ratio = p[sel] / base[sel]
    with np.errstate(divide="ignore"):  # a digitally silent stretch gives log10(0) = -inf, stored as 0
        prom = float(np.log10(ratio.max()))
    excess = np.where(p > 4.0 * base, p - base, 0.0)
    share = float(np.log10(excess[(f >= lo) & (f < 2000)].sum() / (p.sum() + 1e-30) + 1e-9))
    return prom, share


def _extra_features(
    x: np.ndarray,
    e: np.ndarray,
    lag: int,
    fs: int,
    structure: Structure,
    hp: np.ndarray,
    psd: tuple[np.ndarray, np.ndarray],
    hf_le: tuple[np.ndarray, float] | None = None,
) -> dict[str, float]:
    """Level detectors and heart-cycle regularity features (added for issue 4's targets).

    * ``tonal_prom``, ``tonal_share``: :func:`_tonal_lines` of ``x`` (hum level).
    * ``seg_periodicity_min``, ``seg_periodicity_med``, ``seg_periodic_share``: the envelope ``e`` is cut
      into 3 s windows (hop 1.5 s); per window, the degree of periodicity (peak-to-valley of the
      window's autocorrelation, heart rates 40-200 bpm, as ``periodicity_heart``); the minimum, the
      median, and the share of windows above 0.3 (the share of the recording with a periodic
      envelope; after the sub-sequence periodicity of Li et al. 2011, here summarised over all windows
      instead of picking the best one).
    * ``beat_regularity``: envelope peaks ``t_i`` (``scipy.signal.find_peaks`` on ``e`` with height 0.5,
      distance 0.2 s); the share of peaks with another peak within ``+-10 %`` of one cycle length
      ``T`` (the heart-rate autocorrelation lag) later: ``mean_i [min_j |t_j - t_i - T| <= 0.1 T + 1 sample]`` (S1/S2
      regularity; a noise burst or speech gives unmatched peaks; our own design).
    * ``env_peak_interval_cv``: coefficient of variation of the intervals between every other envelope
      peak ``t_{i+2} - t_i`` (about one S1-S2-S1 cycle), capped at 2; 2 when under 3 peaks (cycle
      regularity; our own design).
    * ``hf_burst_share``: share of 100 ms frames whose energy of ``x`` above 400 Hz exceeds 4x the
      median frame (10^0.6) (friction/handling bursts, rub; the time-share counterpart of ``hf_burst``;
      our own design).
    * ``hi_band_loss``: ``log10(P[0.6 B, B) / P[0.2 B, 0.6 B))`` of ``x`` (Welch PSD), ``B`` = the top band
      edge (250 Hz heart, 1000 Hz lung): the spectral tilt across the band (muffling removes the top;
      our own design, in the family of Grooby's PSD band ratios ``power_sdr``).
    """
    out: dict[str, float] = {}
    out["tonal_prom"], out["tonal_share"] = _tonal_lines(x, fs)
    win, hop = 3 * FE, int(1.5 * FE)
    pers = []
    for s0 in range(0, max(1, e.size - win + 1), hop):
        seg = e[s0 : s0 + win]
        if seg.size < 2 * FE:
            break
        sd = float(np.std(seg))
        if sd <= 0:
            pers.append(0.0)
            continue
        pers.append(_acf_peak(_autocorr((seg - seg.mean()) / sd), HR_RANGE, prominence=False)[2])
    if pers:
        pa = np.asarray(pers)
        out["seg_periodicity_min"] = float(pa.min())
        out["seg_periodicity_med"] = _Sorted(pa).median()
        out["seg_periodic_share"] = float(np.mean(pa > 0.3))
    pk, _ = signal.find_peaks(e, height=0.5, distance=max(1, int(0.2 * FE)))
    if pk.size >= 3 and lag >= 2:
        t = pk.astype(float)
        d = np.abs(t[None, :] - t[:, None] - lag)
        out["beat_regularity"] = float(np.mean(d.min(axis=1) <= 0.1 * lag + 1.0))
        iv = t[2:] - t[:-2]
        out["env_peak_interval_cv"] = float(min(2.0, np.std(iv) / (np.mean(iv) + 1e-9)))
    else:
        out["env_peak_interval_cv"] = 2.0
    step10 = fs // 10
    nf = hp.size // step10
    if nf >= 3:
        if hf_le is None:  # the 100 ms frame energies above 400 Hz and their median, as extract_features has them
            le = np.log10((hp[: nf * step10].reshape(nf, step10) ** 2).mean(axis=1) + 1e-12)
            hf_le = (le, _Sorted(le).median())
        out["hf_burst_share"] = float(np.mean(hf_le[0] > hf_le[1] + 0.6))
    f, p = psd
    top = 250.0 if structure == "heart" else 1000.0
    out["hi_band_loss"] = float(
        np.log10(
            (_band_power(f, p, 0.6 * top, top) + 1e-20) / (_band_power(f, p, 0.2 * top, 0.6 * top) + 1e-20)
        )
    )
    return out


_SYNC_BANDS = ((25, 100), (100, 200), (200, 400), (400, 800), (800, 1600))
_SYNC_NPERSEG, _SYNC_HOP = 128, 40  # 32 ms Hann frames every 10 ms at 4 kHz
_SYNC_LAGS = (0.35, 1.6)  # s: heart cycles of 37-170 bpm


def _pearson(a: np.ndarray, b: np.ndarray) -> float:
    a = a - a.mean()
    b = b - b.mean()
    return float(np.dot(a.ravel(), b.ravel()) / (np.linalg.norm(a) * np.linalg.norm(b) + 1e-12))


def _beat_sync_features(x: np.ndarray, fs: int) -> dict[str, float]:
    """Beat-synchrony and transient features of the short-time spectrum of ``x`` (added for issue 4).

    Why: on PASCAL, the earlier features told *normal* recordings from *noisy normal* ones well (pooled
    grouped-CV AUC 0.93) but scored clean **murmur** recordings almost as low as noisy ones (AUC 0.70
    among murmur recordings): a murmur puts energy at 100-600 Hz, as noise does. What sets them apart is
    timing: a murmur repeats with every heart cycle, noise does not; and the noise in PASCAL's *noisy*
    recordings is mostly broadband clicks and friction reaching 800-1600 Hz, well above any heart sound.
    All are our own design for this project (band-wise envelope periodicity after the autocorrelation
    SQIs of Springer et al. 2016 and Grooby et al.; the others are frame-energy statistics).

    ``X(f, t)``: STFT of ``x`` (128-sample Hann frames = 32 ms, hop 10 ms at 4 kHz);
    ``E_b(t) = log10 sum_{f in b} |X(f, t)|^2`` per band ``b`` (Hz); ``T``: the heart-cycle lag, the
    argmax over 0.35-1.6 s of ``r_{25-100} + r_{100-200}`` with ``r_b`` the normalised autocorrelation
    of ``E_b``.

    * ``bandper_{b}_hr``: ``r_b(T)`` for ``b`` = 25-100, 100-200, 200-400, 400-800, 800-1600 (the band
      repeats with the heart cycle: heart sounds and murmurs do, noise does not);
      ``bandper_{b}_max``: ``max r_b`` over the lag range (the band's own best periodicity).
    * ``sync_200_400``, ``sync_800_1600``: Pearson correlation of ``E_b`` with ``E_{100-200}`` at zero lag
      (energy there rises and falls with the heart sounds).
    * With ``L = E_{25-200}``, ``M = E_{250-500}``, ``H = E_{500-1500}``:
      ``hf_at_beats = median(H - L | L >= q90(L))`` (how much high band the loudest heart-sound frames
      carry; a click at every beat raises it) and ``hf_at_beats_excess`` = that minus ``median(H - L)``;
      ``hf_lf_corr = corr(L, H)``; ``hf_kurtosis``: Fisher kurtosis of ``10^H`` (impulsiveness of the
      high band); ``hf_click_rate``: share of frames with ``H > median(H) + 1.5`` (15 dB over the
      floor); ``hf_q95_spread``, ``mid_q95_spread``, ``lf_q95_spread``: ``q95 - median`` of ``H``,
      ``M``, ``L``; ``hf_lf_peak99 = q99(H) - q99(L)``.
    * ``hf_peak_ratio_800_1600``, ``hf_peak_ratio_500_1000``: ``q99.9(E_b) - q99.9(L)``, the loudest
      high-band frame over the loudest heart-sound frame in decades (alone, AUC 0.85 on PASCAL full
      recordings and 0.84 on 4 s crops; recording length alone gives 0.74 and 0.50). For a recording
      sampled at 2 kHz the 800-1600 Hz band is empty; the 500-1000 Hz one still reads it.
    * ``st_periodicity_hr``: Pearson correlation of the log spectrogram ``log10 |X|^2`` (25-1600 Hz,
      each frequency's mean removed) with itself ``T`` later (the whole spectro-temporal pattern of a beat
      repeats); ``st_periodicity_hi``, ``st_periodicity_mid``: the same over 200-1600 and 200-800 Hz;
      ``st_periodicity_best``: its maximum over the lag range.

    Under 1.7 s of audio (too short for the lag range) the features are 0.
    """
    out: dict[str, float] = {}
    if x.size < _SYNC_NPERSEG * 2:
        return out
    win = _window("numpy-hanning", _SYNC_NPERSEG)
    frames = np.lib.stride_tricks.sliding_window_view(x, _SYNC_NPERSEG)[::_SYNC_HOP] * win
    pw = (np.abs(np.fft.rfft(frames, axis=1)) ** 2).T
    f = np.fft.rfftfreq(_SYNC_NPERSEG, 1.0 / fs)

    def band(lo: float, hi: float) -> np.ndarray:
        return np.asarray(np.log10(pw[(f >= lo) & (f < hi)].sum(axis=0) + 1e-10))

    low, mid, high = band(25, 200), band(250, 500), band(500, 1500)
    s_low, s_mid, s_high = _Sorted(low), _Sorted(mid), _Sorted(high)
    top = low >= s_low.q(0.9)
    rel = high - low
    out["hf_at_beats"] = _Sorted(rel[top]).median()
    out["hf_at_beats_excess"] = out["hf_at_beats"] - _Sorted(rel).median()
    out["hf_lf_corr"] = _pearson(low, high)
    out["hf_kurtosis"] = _kurtosis(10.0**high)
    med_h = s_high.median()
    out["hf_click_rate"] = float(np.mean(high > med_h + 1.5))
    out["hf_q95_spread"] = s_high.q(0.95) - med_h
    out["mid_q95_spread"] = s_mid.q(0.95) - s_mid.median()
    out["lf_q95_spread"] = s_low.q(0.95) - s_low.median()
    out["hf_lf_peak99"] = s_high.q(0.99) - s_low.q(0.99)
    peak_low = s_low.q(0.999)
    out["hf_peak_ratio_800_1600"] = _Sorted(band(800, 1600)).q(0.999) - peak_low
    out["hf_peak_ratio_500_1000"] = _Sorted(band(500, 1000)).q(0.999) - peak_low

    hop_s = _SYNC_HOP / fs
    lo, hi = int(_SYNC_LAGS[0] / hop_s), int(_SYNC_LAGS[1] / hop_s)
    n = pw.shape[1]
    if n <= hi + 5:
        return out
    envs = {f"{a}_{b}": band(a, b) for a, b in _SYNC_BANDS}
    acfs = {k: _autocorr(v - v.mean()) for k, v in envs.items()}
    lag = lo + int(np.argmax((acfs["25_100"] + acfs["100_200"])[lo:hi]))
    for k, a in acfs.items():
        out[f"bandper_{k}_hr"] = float(a[lag])
        out[f"bandper_{k}_max"] = float(a[lo:hi].max())
    out["sync_200_400"] = _pearson(envs["200_400"], envs["100_200"])
    out["sync_800_1600"] = _pearson(envs["800_1600"], envs["100_200"])

    keep = (f >= 25) & (f < 1600)
    g = np.log10(pw[keep] + 1e-10)
    g -= g.mean(axis=1, keepdims=True)
    fk = f[keep]

    m = sp_fft.next_fast_len(2 * n, real=True)
    spec = np.fft.rfft(g, m, axis=1)
    power = spec.real**2 + spec.imag**2
    energy = g * g
    sh = np.arange(n)

    def shifted(rows: np.ndarray) -> np.ndarray:
        """Correlation of ``g[rows]`` with itself ``s`` frames later, for every ``s < n``:
        ``sum u v / sqrt(sum u^2 sum v^2)`` with ``u = g[rows, :-s]``, ``v = g[rows, s:]`` (numerator by
        FFT along time, the norms from cumulative sums)."""
        num = np.fft.irfft(power[rows].sum(axis=0), m)[:n]
        c = np.concatenate(([0.0], np.cumsum(energy[rows].sum(axis=0))))
        return np.asarray(num / (np.sqrt(c[n - sh] * (c[n] - c[sh])) + 1e-12))

    full = shifted(np.ones(fk.size, dtype=bool))
    out["st_periodicity_hr"] = float(full[lag])
    out["st_periodicity_hi"] = float(shifted(fk >= 200)[lag])
    out["st_periodicity_mid"] = float(shifted((fk >= 200) & (fk < 800))[lag])
    out["st_periodicity_best"] = float(full[lo:hi].max())
    return out
