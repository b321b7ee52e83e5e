"""Stethoscope sound synthesis for the simulated patient.

The simulated stethoscope asks this module for the audio heard at the pressed point. The *true*
quality of the sound-quality field at that point (``quality`` in [0, 1]), the contact force and
whether the chest piece touches the skin set the **clarity**: the ratio of target signal (heart or
lung sound) to the noise mix.

Model (all levels are RMS amplitudes; ``q_eff`` is the effective quality):

* ``q_eff = quality * force_factor(force_n)`` with contact, ``0`` without.
* target-to-noise ratio in dB: ``snr_db = SNR_MIN_DB + (SNR_MAX_DB - SNR_MIN_DB) * q_eff`` (monotonic in
  ``quality``; it falls when the force is away from 7 N and collapses without contact).
* the noise mix (normalised to unit RMS, then scaled to ``target_rms / 10**(snr_db / 20)``):
  contact rub (band-limited bursts, heavier when pressing too lightly: air leak), motor hum
  (harmonics of a 50-120 Hz fundamental), ambient (pink-ish) noise, and the *other* structure's
  sound (breath over heart, heart over lung).
* too hard a press (``force_n > 7``) also muffles the target: a low-pass whose cutoff falls with force.

Heart target: S1 and S2 as Gaussian-windowed damped tones (S1 ~ 40-70 Hz and ~100 ms, S2 ~ 60-110 Hz
and ~80 ms; frequencies after Leatham's classic description of heart sounds), over cardiac cycles at
``heart_rate_bpm`` with 3 % beat-to-beat jitter; systole lasts ``0.3 s`` scaled by ``sqrt(RR)``
(Bazett-like); an optional systolic murmur is band-limited noise (100-400 Hz) with a diamond
(crescendo-decrescendo) envelope between S1 and S2.

Lung target: breath noise (white noise band-passed to 100-1000 Hz with a -6 dB/octave slope above
200 Hz) shaped by a breathing envelope at ``resp_rate_bpm``: inspiration for 40 % of the cycle (louder),
expiration for 60 % (quieter, fading), after the normal vesicular breath sound pattern.

With ``source`` a real clean recording replaces the synthetic target (resampled with
``scipy.signal.resample_poly`` to ``sample_rate``, looped or cropped to length).

Everything random comes from the caller's ``np.random.Generator``; the output is float32 mono in
[-1, 1].
"""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import numpy as np
import soundfile as sf
from scipy import signal

from auscultate.logs.vocabulary import Structure

__all__ = [
    "SoundSynthesisError",
    "force_factor",
    "load_clean_sources",
    "synthesize",
    "OPTIMAL_FORCE_N",
    "SNR_MIN_DB",
    "SNR_MAX_DB",
]

OPTIMAL_FORCE_N = 7.0
"""Contact force (N) at which the chest piece couples best (the paper's press target)."""
SNR_MIN_DB = -12.0
"""Target-to-noise ratio at effective quality 0 (target barely present)."""
SNR_MAX_DB = 24.0
"""Target-to-noise ratio at effective quality 1 (clear sound, little noise)."""
TARGET_RMS = 0.08
"""RMS level of the target signal before the noise is added (about -22 dBFS)."""
NO_CONTACT_RMS = 0.02
"""RMS level of ambient + rub when the chest piece is off the skin."""
_FORCE_LOG_WIDTH = 0.45
"""Width (in natural-log units of force) of the force factor's bell curve."""


class SoundSynthesisError(ValueError):
    """Bad argument to the sound synthesizer (one-line message says what to change)."""


def force_factor(force_n: float) -> float:
    """Coupling factor of the contact force, in [0, 1], equal to 1 at 7 N.

    ``f(F) = exp(-0.5 * (ln(F / 7) / 0.45)**2)`` for ``F > 0`` and ``0`` otherwise: a bell curve in
    log-force, so halving the force (3.5 N) gives about 0.30 and 10 N gives about 0.73.
    """
    if not np.isfinite(force_n):
        raise SoundSynthesisError(f"force_n must be a finite number of newtons, got {force_n!r}")
    if force_n <= 0.0:
        return 0.0
    z = np.log(force_n / OPTIMAL_FORCE_N) / _FORCE_LOG_WIDTH
    return float(np.exp(-0.5 * z * z))


def _bandpass(x: np.ndarray, lo: float, hi: float, fs: int, order: int = 4) -> np.ndarray:
    """Zero-phase Butterworth band-pass; edges are clipped below Nyquist."""
    nyq = 0.5 * fs
    hi = min(hi, 0.95 * nyq)
    lo = min(lo, 0.5 * hi)
    sos = signal.butter(order, [lo, hi], btype="bandpass", fs=fs, output="sos")
    return np.asarray(signal.sosfiltfilt(sos, x))


def _lowpass(x: np.ndarray, cutoff: float, fs: int, order: int = 4) -> np.ndarray:
    cutoff = min(cutoff, 0.95 * 0.5 * fs)
    sos = signal.butter(order, cutoff, btype="lowpass", fs=fs, output="sos")
    return np.asarray(signal.sosfiltfilt(sos, x))


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else 0.0


def _unit_rms(x: np.ndarray) -> np.ndarray:
    r = _rms(x)
    return x / r if r > 1e-12 else x


def _tone_burst(
    t: np.ndarray, center: float, dur: float, f0: float, f1: float, rng: np.random.Generator
) -> np.ndarray:
    """Gaussian-windowed tone gliding from f0 to f1 around ``center`` (s), about ``dur`` long."""
    sigma = dur / 5.0
    tt = t - center
    win = np.exp(-0.5 * (tt / sigma) ** 2)
    freq = f0 + (f1 - f0) * np.clip((tt + dur / 2) / dur, 0.0, 1.0)
    dt = float(t[1] - t[0]) if t.size > 1 else 0.0  # a one-sample segment at the very end of a recording
    phase = 2.0 * np.pi * np.cumsum(freq) * dt + rng.uniform(0, 2 * np.pi)
    return np.asarray(win * np.sin(phase))


def _heart_signal(
    n: int, fs: int, rng: np.random.Generator, heart_rate_bpm: float, murmur: bool
) -> np.ndarray:
    """S1/S2 (plus optional systolic murmur) over jittered cardiac cycles, unit RMS."""
    out = np.zeros(n)
    rr_mean = 60.0 / heart_rate_bpm
    t_beat = rng.uniform(0.0, rr_mean)  # first S1 onset
    seconds = n / fs
    while t_beat < seconds + 0.2:
        rr = rr_mean * (1.0 + 0.03 * rng.standard_normal())
        systole = 0.3 * np.sqrt(rr)
        lo = max(0, int((t_beat - 0.15) * fs))
        hi = min(n, int((t_beat + systole + 0.2) * fs))
        if hi > lo:
            t = np.arange(lo, hi) / fs
            a1 = 1.0 + 0.1 * rng.standard_normal()
            a2 = 0.7 + 0.08 * rng.standard_normal()
            seg = a1 * _tone_burst(t, t_beat + 0.05, 0.10, 45.0 + 10 * rng.random(), 65.0, rng)
            seg += a2 * _tone_burst(t, t_beat + systole, 0.08, 70.0 + 15 * rng.random(), 100.0, rng)
            if murmur:
                m0, m1 = t_beat + 0.11, t_beat + systole - 0.05
                env = np.clip(1.0 - np.abs((t - 0.5 * (m0 + m1)) / (0.5 * (m1 - m0))), 0.0, None)
                noise = rng.standard_normal(t.size)
                if t.size > 30:
                    noise = _bandpass(noise, 100.0, 400.0, fs, order=2)
                seg += 0.35 * env * noise / max(_rms(noise), 1e-12)
            out[lo:hi] += seg
        t_beat += rr
    return _unit_rms(out)


def _lung_signal(n: int, fs: int, rng: np.random.Generator, resp_rate_bpm: float) -> np.ndarray:
    """Vesicular breath noise under an inspiration/expiration envelope, unit RMS."""
    noise = rng.standard_normal(n + 2 * fs)
    noise = _bandpass(noise, 100.0, 1000.0, fs, order=3)
    # -6 dB/octave above 200 Hz: a first-order low-pass at 200 Hz.
    sos = signal.butter(1, min(200.0, 0.4 * fs), btype="lowpass", fs=fs, output="sos")
    noise = 0.5 * noise + np.asarray(signal.sosfiltfilt(sos, noise)) * 2.0
    noise = noise[fs : fs + n]
    period = 60.0 / resp_rate_bpm
    t = np.arange(n) / fs + rng.uniform(0.0, period)
    phase = np.mod(t, period) / period
    insp = phase < 0.4
    insp_env = np.clip(np.sin(np.pi * np.minimum(phase, 0.4) / 0.4), 0.0, None) ** 0.8
    exp_env = 0.55 * np.clip(np.cos(0.5 * np.pi * np.maximum(phase - 0.4, 0.0) / 0.6), 0.0, None) ** 1.5
    env = np.where(insp, insp_env, exp_env)
    env = np.clip(env, 0.0, None) * (1.0 + 0.05 * rng.standard_normal())
    return _unit_rms(env * noise)


def _pink(n: int, rng: np.random.Generator) -> np.ndarray:
    """Pink (1/f power) noise by spectral shaping of white noise."""
    spec = np.fft.rfft(rng.standard_normal(n))
    f = np.arange(spec.size, dtype=float)
    f[0] = 1.0
    return _unit_rms(np.fft.irfft(spec / np.sqrt(f), n))


def _rub(n: int, fs: int, rng: np.random.Generator, rate_hz: float) -> np.ndarray:
    """Contact rub: random broadband bursts (20-60 ms, 30 Hz-1.5 kHz) at ``rate_hz`` per second."""
    out = np.zeros(n)
    n_bursts = rng.poisson(rate_hz * n / fs)
    for _ in range(int(n_bursts)):
        dur = int(fs * rng.uniform(0.02, 0.06))
        start = int(rng.integers(0, max(1, n - dur)))
        burst = rng.standard_normal(dur) * np.hanning(dur) * rng.uniform(0.5, 1.5)
        out[start : start + dur] += burst
    # scratchy hiss under the bursts
    out += 0.15 * rng.standard_normal(n)
    return _unit_rms(_bandpass(out, 30.0, 1500.0, fs, order=2))


def _hum(n: int, fs: int, rng: np.random.Generator) -> np.ndarray:
    """Motor hum: a fundamental in 50-120 Hz and its harmonics with slow amplitude wobble."""
    f0 = rng.uniform(50.0, 120.0)
    t = np.arange(n) / fs
    out = np.zeros(n)
    for k in range(1, 6):
        fk = k * f0
        if fk >= 0.45 * fs:
            break
        out += (1.0 / k) * np.sin(2 * np.pi * fk * t + rng.uniform(0, 2 * np.pi))
    wobble = 1.0 + 0.2 * np.sin(2 * np.pi * rng.uniform(0.1, 0.5) * t + rng.uniform(0, 2 * np.pi))
    return _unit_rms(out * wobble)


def _fit_source(source: np.ndarray, source_rate: int, sample_rate: int, n: int) -> np.ndarray:
    """Resample a clean recording to ``sample_rate``, loop or crop it to ``n`` samples, unit RMS."""
    x = np.asarray(source, dtype=float)
    if x.ndim != 1 or x.size == 0:
        raise SoundSynthesisError(f"source must be a non-empty mono 1-D array, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise SoundSynthesisError("source contains NaN or infinite samples; clean the recording first")
    if source_rate != sample_rate:
        frac = Fraction(sample_rate, source_rate).limit_denominator(1000)
        x = np.asarray(signal.resample_poly(x, frac.numerator, frac.denominator))
    x = x - np.mean(x)
    if x.size < n:
        x = np.tile(x, int(np.ceil(n / x.size)))
    x = x[:n]
    if _rms(x) < 1e-9:
        raise SoundSynthesisError("source recording is silent; pass a recording with audible sound")
    return _unit_rms(x)


def synthesize(
    structure: Structure,
    quality: float,
    seconds: float,
    sample_rate: int,
    rng: np.random.Generator,
    force_n: float = 7.0,
    contact: bool = True,
    heart_rate_bpm: float = 72.0,
    resp_rate_bpm: float = 15.0,
    murmur: bool = False,
    source: np.ndarray | None = None,
    source_rate: int | None = None,
    force_trace: np.ndarray | None = None,
) -> np.ndarray:
    """Synthesize what the stethoscope hears: float32 mono in [-1, 1], ``round(seconds*sample_rate)`` long.

    ``quality`` in [0, 1] is the true quality field at the pressed point. The target-to-noise ratio is
    ``snr_db = -12 + 36 * quality * force_factor(force_n)`` dB (see the module docstring), so clarity
    rises monotonically with ``quality``, falls when ``force_n`` is away from 7 N (too light: more rub
    and air leak; too hard: muffled target) and collapses with ``contact=False`` (ambient + rub only).
    ``source`` (with ``source_rate``) replaces the synthetic target with a real clean recording.
    ``force_trace`` (the contact force over the recording, N, evenly spaced, from an arm that simulates
    the hold) makes the ratio follow the force sample by sample (linear between its points; where it is 0
    the chest piece is off the skin: no target, the off-skin noise level); its mean replaces ``force_n``.
    """
    if structure not in ("heart", "lung"):
        raise SoundSynthesisError(f"structure must be 'heart' or 'lung', got {structure!r}")
    if not (np.isfinite(quality) and 0.0 <= quality <= 1.0):
        raise SoundSynthesisError(f"quality must be in [0, 1], got {quality!r}")
    if not (np.isfinite(seconds) and seconds > 0.0):
        raise SoundSynthesisError(f"seconds must be > 0, got {seconds!r}")
    if int(sample_rate) != sample_rate or sample_rate < 1000:
        raise SoundSynthesisError(f"sample_rate must be an integer >= 1000 Hz, got {sample_rate!r}")
    if not (np.isfinite(heart_rate_bpm) and 20.0 <= heart_rate_bpm <= 250.0):
        raise SoundSynthesisError(f"heart_rate_bpm must be in [20, 250], got {heart_rate_bpm!r}")
    if not (np.isfinite(resp_rate_bpm) and 4.0 <= resp_rate_bpm <= 60.0):
        raise SoundSynthesisError(f"resp_rate_bpm must be in [4, 60], got {resp_rate_bpm!r}")
    if source is not None and (source_rate is None or int(source_rate) <= 0):
        raise SoundSynthesisError("source given without a positive source_rate; pass source_rate in Hz")
    fs = int(sample_rate)
    n = int(round(seconds * fs))
    if n < 16:
        raise SoundSynthesisError(f"seconds * sample_rate gives {n} samples; ask for at least 16")
    ft: np.ndarray | None = None
    if force_trace is not None and contact:
        ft = np.asarray(force_trace, dtype=np.float64).ravel()
        if ft.size == 0 or not bool(np.all(np.isfinite(ft))) or bool(np.any(ft < 0.0)):
            raise SoundSynthesisError("force_trace must be a non-empty array of finite forces >= 0 N")
        force_n = float(np.mean(ft))
    ff = force_factor(force_n)

    light = float(np.clip((OPTIMAL_FORCE_N - force_n) / OPTIMAL_FORCE_N, 0.0, 1.0)) if contact else 1.0
    hard = float(np.clip((force_n - OPTIMAL_FORCE_N) / OPTIMAL_FORCE_N, 0.0, 1.0)) if contact else 0.0

    rub = _rub(n, fs, rng, rate_hz=0.5 + 6.0 * light)
    ambient = _pink(n, rng)
    if not contact:
        mix = 0.8 * rub + 1.0 * ambient
        out = NO_CONTACT_RMS * _unit_rms(mix)
        return np.clip(out, -1.0, 1.0).astype(np.float32)

    if source is not None:
        target = _fit_source(source, int(source_rate), fs, n)  # type: ignore[arg-type]
    elif structure == "heart":
        target = _heart_signal(n, fs, rng, heart_rate_bpm, murmur)
    else:
        target = _lung_signal(n, fs, rng, resp_rate_bpm)
    if hard > 0.0:
        cutoff = (250.0 if structure == "heart" else 1000.0) * (1.0 - 0.7 * hard)
        target = _unit_rms(_lowpass(target, max(cutoff, 40.0), fs))

    hum = _hum(n, fs, rng)
    if structure == "heart":
        cross = _lung_signal(n, fs, rng, resp_rate_bpm)
    else:
        cross = _heart_signal(n, fs, rng, heart_rate_bpm, murmur=False)
    w = rng.uniform(0.7, 1.3, size=4)
    mix = w[0] * (0.6 + 1.4 * light) * rub + w[1] * 0.6 * hum + w[2] * 0.7 * ambient + w[3] * 0.8 * cross
    if ft is not None:
        f_t = np.interp(np.linspace(0.0, 1.0, n), np.linspace(0.0, 1.0, ft.size), ft) if ft.size > 1 else np.full(n, ft[0])
        on = f_t > 0.0
        z = np.log(np.where(on, f_t, OPTIMAL_FORCE_N) / OPTIMAL_FORCE_N) / _FORCE_LOG_WIDTH
        ff_t = np.where(on, np.exp(-0.5 * z * z), 0.0)
        snr_t = SNR_MIN_DB + (SNR_MAX_DB - SNR_MIN_DB) * float(quality) * ff_t
        noise_t = np.where(on, TARGET_RMS / 10.0 ** (snr_t / 20.0), NO_CONTACT_RMS)
        out = TARGET_RMS * target * on + noise_t * _unit_rms(mix)
    else:
        q_eff = float(quality) * ff
        snr_db = SNR_MIN_DB + (SNR_MAX_DB - SNR_MIN_DB) * q_eff
        noise_rms = TARGET_RMS / 10.0 ** (snr_db / 20.0)
        out = TARGET_RMS * target + noise_rms * _unit_rms(mix)
    peak = float(np.max(np.abs(out)))
    if peak > 0.99:
        out *= 0.99 / peak
    return out.astype(np.float32)


def load_clean_sources(folder: Path, structure: Structure) -> list[tuple[np.ndarray, int]]:
    """Read clean recordings to use as ``synthesize(source=...)``: ``[(mono float64 audio, rate), ...]``.

    Looks in ``folder/<structure>/`` when it exists, else in ``folder`` itself, for ``*.wav`` files
    (recursively, sorted by path so the order is deterministic). Multi-channel files are averaged to
    mono. Raises :class:`SoundSynthesisError` when the folder is missing or holds no readable WAV.
    """
    if structure not in ("heart", "lung"):
        raise SoundSynthesisError(f"structure must be 'heart' or 'lung', got {structure!r}")
    folder = Path(folder)
    if not folder.is_dir():
        raise SoundSynthesisError(f"clean-source folder {folder} does not exist; pass a folder of WAV files")
    sub = folder / structure
    root = sub if sub.is_dir() else folder
    files = sorted(p for p in root.rglob("*") if p.is_file() and p.suffix.lower() == ".wav")
    out: list[tuple[np.ndarray, int]] = []
    for p in files:
        try:
            data, rate = sf.read(str(p), dtype="float64", always_2d=True)
        except (RuntimeError, sf.LibsndfileError) as exc:
            raise SoundSynthesisError(f"cannot read {p}: {exc}; remove or re-encode it as WAV") from exc
        if data.shape[0] == 0:
            continue
        out.append((data.mean(axis=1), int(rate)))
    if not out:
        raise SoundSynthesisError(
            f"no readable .wav files under {root}; put clean {structure} recordings there"
        )
    return out
