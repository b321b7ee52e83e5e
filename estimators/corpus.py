"""Training/evaluation corpora: real labelled recordings, graded degradations, simulator recordings.

Every sample carries its patient group so that splits never put one patient on both sides. Labels:

* real (``kind="real"``): PASCAL good -> :data:`GOOD_Q`, poor -> :data:`POOR_Q` (binary human labels,
  mapped to the paper's 0-1 scale: "clear" about 0.8, "noise obscures the signal" about 0.25);
  a labelled folder's own graded ``quality``.
* degraded (``kind="degraded"``): ``q = q0 * (1 - level)`` of a clean real source (``q0`` = GOOD_Q);
  heart sources are PASCAL-good and CirCor recordings of patients with a decided murmur label and
  segmented fraction >= 0.6; lung sources are ICBHI recordings. Levels are uniform in [0, 1] for every
  degraded copy (no forced undegraded copy: those duplicate the real rows).
* simulator (``kind="sim"``): the simulator's ``synthesize`` output (module passed in), ``q = quality *
  force_factor(force)`` with contact and 0 without.

Recordings are cropped (10 s, and some 4 s crops) so that recording length cannot act as a shortcut.

Degraded copies are made at the working rate (4 kHz): a source at another rate (ICBHI's 44.1 kHz
recordings) is resampled first. Degrading at 44.1 kHz spread white noise (``muffle``) over 0-22 kHz, of
which the estimator, working at 4 kHz, keeps only 0-2 kHz: the same level then meant about 10 dB less
audible noise for a 44.1 kHz source than for a 4 kHz one, an inconsistent label (issue 4).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from auscultate.logs.vocabulary import Structure

from .audio import WORKING_RATE, read_wav, to_working_rate
from .datasets import Recording, load_circor, load_icbhi, load_labeled_folder, load_pascal
from .degrade import KINDS, degrade, recolor

__all__ = [
    "Sample",
    "GOOD_Q",
    "POOR_Q",
    "DEVICE_TILT",
    "AUGMENT_TILT",
    "build_corpus",
    "split_groups",
    "dataset_folds",
    "SimFn",
]

GOOD_Q = 0.8
POOR_Q = 0.25

SimFn = Callable[..., np.ndarray]


@dataclass(frozen=True)
class Sample:
    """One training/evaluation example (audio at its own rate) with its label and provenance."""

    audio: np.ndarray
    rate: int
    quality: float
    group: str
    # "real" | "real_crop4" (centre 4 s) | "degraded" | "augmented" (training only) | "sim" |
    # "weak" (evaluation only)
    kind: str
    dataset: str
    good: bool | None = None
    detail: str = ""
    weak: float | None = None


def split_groups(groups: list[str], test_fraction: float, seed: int) -> set[str]:
    """Choose test groups: per dataset prefix (text before the first ``_``), a seeded ``test_fraction``."""
    rng = np.random.default_rng(seed)
    by_prefix: dict[str, list[str]] = {}
    for g in sorted(set(groups)):
        by_prefix.setdefault(g.split("_", 1)[0], []).append(g)
    test: set[str] = set()
    for _, gs in sorted(by_prefix.items()):
        k = max(1, int(round(test_fraction * len(gs)))) if len(gs) > 1 else 0
        test.update(rng.permutation(gs)[:k].tolist())
    return test


def dataset_folds(groups: Sequence[str], k: int, seed: int) -> np.ndarray:
    """Fold per row: per dataset (group prefix), patients dealt round-robin into ``k`` folds (seeded).

    A patient's rows share a fold. TPOT's inner CV, the report's grouped CV and the nested CV's outer
    folds all use it (with 5 ICBHI patients and ``k=5`` it is leave-one-patient-out)."""
    rng = np.random.default_rng(seed)
    fold_of: dict[str, int] = {}
    by_prefix: dict[str, list[str]] = {}
    for g in sorted(set(groups)):
        by_prefix.setdefault(g.split("_", 1)[0], []).append(g)
    for _, gs in sorted(by_prefix.items()):
        for i, g in enumerate(rng.permutation(gs)):
            fold_of[str(g)] = i % k
    return np.array([fold_of[g] for g in groups])


def _crop(x: np.ndarray, rate: int, seconds: float, rng: np.random.Generator) -> np.ndarray:
    n = int(seconds * rate)
    if x.size <= n:
        return x
    s = int(rng.integers(0, x.size - n + 1))
    return x[s : s + n]


def _thin(recs: list[Recording], k: int | None, seed: int) -> list[Recording]:
    """A seeded subset of ``k`` recordings (all when ``k`` is None), in the original order."""
    if k is None or len(recs) <= k:
        return recs
    keep = set(np.random.default_rng(seed).permutation(len(recs))[:k].tolist())
    return [r for i, r in enumerate(recs) if i in keep]


def labeled_samples(folder: Path, read: Callable[[Path], tuple[np.ndarray, int]] = read_wav) -> list[Sample]:
    """One real sample per rated recording of a clinic's folder (``labels.csv``, see
    :func:`auscultate.estimators.datasets.load_labeled_folder`), at its own rate, named by its file."""
    out = []
    for r in load_labeled_folder(folder):
        x, fs = read(r.path)
        out.append(Sample(x, fs, float(r.quality or 0.0), r.patient, "real", "labeled", r.good, r.path.name))
    return out


class _Cache:
    def __init__(self) -> None:
        self._d: dict[Path, tuple[np.ndarray, int]] = {}

    def get(self, p: Path) -> tuple[np.ndarray, int]:
        if p not in self._d:
            self._d[p] = read_wav(p)
        return self._d[p]


DEVICE_TILT = 0.5
"""``max_tilt`` of :func:`auscultate.estimators.degrade.recolor` on the evaluated degraded copies (+-3 dB/octave)."""
AUGMENT_TILT = 1.5
"""``max_tilt`` on the training-only ``augmented`` copies (+-9 dB/octave): see :func:`build_corpus`."""


@dataclass
class _Copies:
    """Degraded copies of one clean source: random crop, recolour, kind and level per copy."""

    x: np.ndarray
    fs: int
    src: Recording
    noises: list[Recording]
    cache: _Cache
    band_hi: float
    recolor_sources: bool

    def make(self, n: int, rng: np.random.Generator, tilt: float, kind: str) -> Iterator[Sample]:
        x, fs = self.x, self.fs
        for _ in range(n):
            secs = 4.0 if rng.random() < 0.2 else 10.0
            xc = (
                recolor(_crop(x, fs, secs, rng), fs, rng, tilt)
                if self.recolor_sources
                else _crop(x, fs, secs, rng)
            )
            deg = str(rng.choice(KINDS))
            level = float(rng.uniform(0.0, 1.0))
            noise = None
            if deg == "noise":
                nrec = self.noises[int(rng.integers(0, len(self.noises)))]
                nx, nfs = self.cache.get(nrec.path)
                noise = to_working_rate(nx, nfs, fs) if nfs != fs else nx
            y = degrade(xc, fs, deg, level, rng, noise=noise, band_hi=self.band_hi)
            q = GOOD_Q * (1.0 - level)
            yield Sample(
                y.astype(np.float32),
                fs,
                q,
                self.src.patient,
                kind,
                self.src.dataset,
                None,
                f"{deg}@{level:.2f}",
            )


def _sim_samples(structure: Structure, n: int, rng: np.random.Generator, sim_module: Any) -> Iterator[Sample]:
    sim: SimFn = sim_module.synthesize
    force_factor: Callable[[float], float] = sim_module.force_factor
    for i in range(n):
        q = float(rng.uniform(0.0, 1.0))
        force = float(rng.uniform(2.0, 14.0)) if rng.random() < 0.5 else 7.0
        contact = bool(rng.random() > 0.08)
        rate = int(rng.choice([2000, 4000, 4000, 8000]))
        x = sim(
            structure,
            q,
            10.0,
            rate,
            rng,
            force_n=force,
            contact=contact,
            heart_rate_bpm=float(rng.uniform(55, 120)),
            resp_rate_bpm=float(rng.uniform(10, 25)),
            murmur=bool(rng.random() < 0.3),
        )
        label = q * force_factor(force) if contact else 0.0
        yield Sample(x, rate, label, f"sim_{i}", "sim", "sim", detail=f"q={q:.2f} F={force:.1f} c={contact}")


def build_corpus(
    structure: Structure,
    data_root: Path | None,
    seed: int = 0,
    n_degrade: int = 6,
    n_sim: int = 150,
    labeled: Path | None = None,
    max_sources: int | None = None,
    progress: Callable[[str], None] | None = None,
    sim_module: Any | None = None,
    max_real: int | None = None,
    recolor_sources: bool = True,
    n_augment: int = 0,
    augment_tilt: float = AUGMENT_TILT,
) -> list[Sample]:
    """Build the corpus for ``structure`` from ``data_root`` (the ``shared/data`` layout).

    ``n_degrade`` degraded versions (random kind, level uniform in [0, 1]) per clean source crop;
    ``n_sim`` simulator recordings; ``labeled`` adds a clinic's rated folder; ``max_sources`` caps the
    number of clean sources and ``max_real`` the recordings kept per real dataset (both for quick
    tests); ``recolor_sources`` applies :func:`auscultate.estimators.degrade.recolor` (device augmentation) to every
    degraded copy before degrading it.

    ``n_augment`` adds that many more degraded copies per source crop, of kind ``"augmented"``, recoloured
    up to ``augment_tilt`` (default +-9 dB/octave) and drawn from their own seeded random stream, so the
    rest of the corpus is the same with or without them. They are for training only: the trainer fits on
    the augmented copies of its training patients and never scores one (the evaluated copies keep the
    +-3 dB/octave of :data:`DEVICE_TILT`). With 5 ICBHI patients and 4 chest pieces, a held-out patient's
    device is often one no training patient had; 96 such copies per crop took the leave-one-patient-out
    lung MAE from 0.084 to about 0.067-0.070 on an independent corpus (``models/STUDIES_lung.md``).

    ``data_root=None`` uses only ``labeled`` and the simulator. ``sim_module`` is the simulator's sound
    module (an object with ``synthesize`` and ``force_factor``, e.g. ``auscultate.adapters.sim.sound``), passed in
    by the caller so that this package imports no other project package; without it no simulator
    samples are made.
    """
    rng = np.random.default_rng(seed)
    cache = _Cache()
    out: list[Sample] = []
    sources: list[Recording] = []
    noises: list[Recording] = []
    augmented: list[Sample] = []
    band_hi = 250.0 if structure == "heart" else 1000.0
    if data_root is None:
        pascal: list[Recording] = []
        icbhi: list[Recording] = []
    else:
        heart_root = Path(data_root) / "heart"
        pascal = _thin(load_pascal(heart_root / "pascal_chsc2011"), max_real, seed)
        icbhi = load_icbhi(Path(data_root) / "lung" / "icbhi2017")
    if data_root is None:
        pass
    elif structure == "heart":
        for r in pascal:
            if r.good is None:
                continue
            x, fs = cache.get(r.path)
            q = GOOD_Q if r.good else POOR_Q
            out.append(Sample(x, fs, q, r.patient, "real", r.dataset, r.good, r.info))
            if x.size >= 4 * fs:
                c = (x.size - 4 * fs) // 2
                out.append(
                    Sample(x[c : c + 4 * fs], fs, q, r.patient, "real_crop4", r.dataset, r.good, r.info)
                )
        sources = [r for r in pascal if r.good and r.path.parent.name == "set_b"]
        circor = _thin(load_circor(heart_root / "circor_2022"), max_real, seed)
        for r in circor:  # weak labels: evaluation only (quality NaN keeps them out of training)
            x, fs = cache.get(r.path)
            out.append(
                Sample(
                    x,
                    fs,
                    float("nan"),
                    r.patient,
                    "weak",
                    r.dataset,
                    r.weak.get("murmur_unknown") == 0.0,
                    r.info,
                    r.weak.get("segmented_fraction"),
                )
            )
        sources += [
            r
            for r in circor
            if r.weak.get("murmur_unknown") == 0.0 and r.weak.get("segmented_fraction", 0.0) >= 0.6
        ]
        noises = list(icbhi) + [r for r in pascal if r.good is False and r.path.parent.name == "set_a"]
    else:
        sources = list(icbhi)
        noises = [r for r in pascal if r.good and r.path.parent.name == "set_b"]
    if max_sources is not None:
        sources = sources[:max_sources]
    aug_rng = np.random.default_rng([seed, 1])  # its own stream: the evaluated corpus is unchanged
    for i, src in enumerate(sources):
        if progress:
            progress(f"degrading {i + 1}/{len(sources)} {src.path.name}")
        x, fs = cache.get(src.path)
        if fs != WORKING_RATE:  # degrade at the rate the estimator works at (see the module docstring)
            x, fs = to_working_rate(x, fs), WORKING_RATE
        n_crops = 1 if structure == "heart" else max(1, int(x.size / fs // 7))
        copies = _Copies(x, fs, src, noises, cache, band_hi, recolor_sources)
        out.extend(copies.make(n_crops * n_degrade, rng, DEVICE_TILT, "degraded"))
        if n_augment > 0:
            augmented.extend(copies.make(n_crops * n_augment, aug_rng, augment_tilt, "augmented"))
    if labeled is not None:
        out.extend(labeled_samples(labeled, cache.get))
    if sim_module is not None and n_sim > 0:
        out.extend(_sim_samples(structure, n_sim, rng, sim_module))
    return out + augmented
