"""Dataset loaders for heart and lung recordings, with validation and one-line errors.

Each loader reads one public layout (as kept in ``../shared/data``, see its MANIFEST.md) and returns
:class:`Recording` records: where the audio is, which patient it came from (for patient-wise splits),
and the quality label where the dataset has one.

* :func:`load_pascal` - PASCAL CHSC 2011 (Kaggle "heartbeat-sounds" layout). Real labels: set_b
  ``noisynormal``/``noisymurmur`` = poor, plain ``normal``/``murmur`` = good; set_a ``artifact`` = poor.
* :func:`load_circor` - CirCor DigiScope 2022. No quality label; weak proxies: patient ``Murmur =
  Unknown`` and ``segmented_fraction`` (from ``DERIVED_quality_proxy.csv`` or computed from the TSVs).
* :func:`load_physionet2016` - PhysioNet/CinC 2016 ``training-*`` folders; quality from
  ``REFERENCE-SQI.csv`` (sqi 1 good, 0 poor) when the file is present (it is not in the bundle).
* :func:`load_icbhi` - ICBHI 2017 ``audio_and_txt_files`` (no quality labels).
* :func:`load_labeled_folder` - a clinic's own folder of WAVs with ``labels.csv`` (``file,quality``
  with quality in [0, 1], optional ``patient`` column), as the paper trained on rated recordings.
"""

from __future__ import annotations

import csv
import re
from dataclasses import dataclass, field
from pathlib import Path

__all__ = [
    "DatasetError",
    "Recording",
    "load_pascal",
    "load_circor",
    "load_physionet2016",
    "load_icbhi",
    "load_labeled_folder",
]


class DatasetError(ValueError):
    """A dataset folder is missing, has the wrong layout, or holds bad labels."""


@dataclass(frozen=True)
class Recording:
    """One recording on disk and what is known about its quality.

    ``good``: real binary label (True good, False poor, None unknown). ``quality``: real graded label
    in [0, 1] where one exists (labeled folders). ``weak``: weak proxies such as CirCor's
    ``murmur_unknown`` (1.0/0.0) and ``segmented_fraction``.
    """

    path: Path
    dataset: str
    patient: str
    good: bool | None = None
    quality: float | None = None
    weak: dict[str, float] = field(default_factory=dict)
    info: str = ""


def _need_dir(root: Path, what: str) -> Path:
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{what} folder {root} does not exist; pass the dataset's root folder")
    return root


def _read_csv(path: Path) -> list[dict[str, str]]:
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            return list(csv.DictReader(fh))
    except OSError as exc:
        raise DatasetError(f"cannot read {path}: {exc}") from exc


_PASCAL_B = re.compile(r"^[a-z]+_[a-z]*_(\d+)_")


def load_pascal(root: Path) -> list[Recording]:
    """PASCAL CHSC 2011: every listed file of ``INCLUDED_files_with_labels.csv`` (or set_a/set_b csvs).

    Patient id: set_b file names carry it (``normal__103_1305031931979_D3.wav`` -> ``b103``); set_a
    names carry only a timestamp, so each set_a file is its own patient. Labels other than
    normal/murmur/artifact (extrahls, extrastole) are kept with ``good=None``.
    """
    root = _need_dir(root, "PASCAL")
    table = root / "INCLUDED_files_with_labels.csv"
    rows: list[tuple[str, str, str]] = []
    if table.is_file():
        for r in _read_csv(table):
            try:
                rows.append((r["file_in_bundle"], r["label"], r.get("sublabel", "") or ""))
            except KeyError as exc:
                raise DatasetError(
                    f"{table} lacks column {exc}; expected file_in_bundle,label,sublabel"
                ) from exc
    else:
        for sub in ("set_a", "set_b"):
            for p in sorted((root / sub).glob("*.wav")):
                label, _, rest = p.name.partition("_")
                sublabel = rest.split("_", 1)[0] if rest and not rest.startswith("_") else ""
                rows.append((f"{sub}/{p.name}", label, sublabel))
    if not rows:
        raise DatasetError(f"no PASCAL recordings found under {root}; expected set_a/ and set_b/ WAVs")
    out: list[Recording] = []
    for rel, label, sublabel in rows:
        path = root / rel
        if not path.is_file():
            raise DatasetError(f"PASCAL table lists {rel} but {path} is missing")
        name = path.name
        if rel.startswith("set_b"):
            m = _PASCAL_B.match(name)
            patient = f"pascal_b{m.group(1)}" if m else f"pascal_{name}"
        else:
            patient = f"pascal_a_{path.stem}"
        good: bool | None
        if sublabel.startswith("noisy") or label == "artifact":
            good = False
        elif label in ("normal", "murmur") and not sublabel:
            good = True
        else:
            good = None
        out.append(Recording(path, "pascal", patient, good=good, info=f"{label}/{sublabel}".rstrip("/")))
    return out


def _segmented_fraction(tsv: Path, duration_s: float) -> float:
    tot = 0.0
    with open(tsv, encoding="utf-8") as fh:
        for line in fh:
            parts = line.split()
            if len(parts) >= 3 and parts[2] in ("1", "2", "3", "4"):
                tot += float(parts[1]) - float(parts[0])
    return tot / duration_s if duration_s > 0 else 0.0


def load_circor(root: Path) -> list[Recording]:
    """CirCor 2022 ``training_data/<pid>.txt`` patient files and their WAVs, with weak quality proxies.

    ``weak["murmur_unknown"]`` is 1.0 when the patient's ``#Murmur`` is ``Unknown`` (annotator could not
    decide, attributed mainly to poor quality); ``weak["segmented_fraction"]`` is the share of the
    recording the expert segmentation labels as S1/systole/S2/diastole.
    """
    root = _need_dir(root, "CirCor")
    data = root / "training_data"
    if not data.is_dir():
        raise DatasetError(f"{root} has no training_data/ folder; point at the CirCor dataset root")
    import soundfile as sf

    proxy: dict[str, float] = {}
    derived = root / "DERIVED_quality_proxy.csv"
    if derived.is_file():
        for r in _read_csv(derived):
            proxy[r["recording"]] = float(r["segmented_fraction"])
    out: list[Recording] = []
    for txt in sorted(data.glob("*.txt")):
        lines = txt.read_text(encoding="utf-8").splitlines()
        if not lines:
            continue
        pid = lines[0].split()[0]
        murmur = ""
        for ln in lines:
            if ln.startswith("#Murmur:"):
                murmur = ln.split(":", 1)[1].strip()
        for ln in lines[1:]:
            parts = ln.split()
            if len(parts) < 3 or ln.startswith("#"):
                continue
            wav = data / parts[2]
            if not wav.is_file():
                continue
            rec = wav.stem
            weak = {"murmur_unknown": 1.0 if murmur == "Unknown" else 0.0}
            if rec in proxy:
                weak["segmented_fraction"] = proxy[rec]
            elif len(parts) >= 4 and (data / parts[3]).is_file():
                weak["segmented_fraction"] = _segmented_fraction(data / parts[3], sf.info(str(wav)).duration)
            out.append(Recording(wav, "circor", f"circor_{pid}", weak=weak, info=f"murmur={murmur}"))
    if not out:
        raise DatasetError(f"no CirCor recordings found under {data}; expected <pid>.txt and WAV files")
    return out


def load_physionet2016(root: Path) -> list[Recording]:
    """PhysioNet/CinC 2016: ``training-*/`` WAVs (``RECORDS-included`` if present, else all).

    Labels: ``REFERENCE-SQI.csv`` (``record,label,sqi``; sqi 1 good, 0 poor) gives ``good`` when present.
    The record is used as the patient id (the challenge does not publish a patient mapping).
    """
    root = _need_dir(root, "PhysioNet 2016")
    subsets = sorted(p for p in root.glob("training-*") if p.is_dir())
    if not subsets:
        raise DatasetError(f"no training-* folders under {root}; point at the PhysioNet 2016 root")
    out: list[Recording] = []
    for sub in subsets:
        sqi: dict[str, bool] = {}
        ref = sub / "REFERENCE-SQI.csv"
        if ref.is_file():
            with open(ref, encoding="utf-8") as fh:
                for line in fh:
                    parts = line.strip().split(",")
                    if len(parts) >= 3:
                        sqi[parts[0]] = parts[2].strip() == "1"
        inc = sub / "RECORDS-included"
        names = inc.read_text().split() if inc.is_file() else [p.stem for p in sorted(sub.glob("*.wav"))]
        for name in names:
            wav = sub / f"{name}.wav"
            if wav.is_file():
                out.append(Recording(wav, "physionet2016", f"pn16_{name}", good=sqi.get(name), info=sub.name))
    if not out:
        raise DatasetError(f"no PhysioNet 2016 WAVs found under {root}")
    return out


def load_icbhi(root: Path) -> list[Recording]:
    """ICBHI 2017: ``audio_and_txt_files/<pid>_<rec>_<loc>_<mode>_<device>.wav`` (or WAVs in ``root``)."""
    root = _need_dir(root, "ICBHI")
    folder = root / "audio_and_txt_files"
    if not folder.is_dir():
        folder = root
    out: list[Recording] = []
    for wav in sorted(folder.glob("*.wav")):
        parts = wav.stem.split("_")
        if len(parts) != 5:
            raise DatasetError(
                f"{wav.name} does not follow ICBHI naming <pid>_<rec>_<loc>_<mode>_<device>.wav"
            )
        out.append(Recording(wav, "icbhi", f"icbhi_{parts[0]}", info=f"{parts[2]}/{parts[4]}"))
    if not out:
        raise DatasetError(f"no ICBHI WAVs found under {folder}")
    return out


def load_labeled_folder(root: Path) -> list[Recording]:
    """A folder of WAVs with ``labels.csv``: columns ``file,quality`` (0-1), optional ``patient``."""
    root = _need_dir(root, "labeled")
    table = root / "labels.csv"
    if not table.is_file():
        raise DatasetError(f"{root} has no labels.csv; write one with columns file,quality[,patient]")
    rows = _read_csv(table)
    if not rows or "file" not in rows[0] or "quality" not in rows[0]:
        raise DatasetError(f"{table} needs the columns file,quality (quality in [0, 1])")
    out: list[Recording] = []
    for i, r in enumerate(rows, start=2):
        path = root / r["file"]
        if not path.is_file():
            raise DatasetError(f"{table} line {i}: file {r['file']} not found in {root}")
        try:
            q = float(r["quality"])
        except ValueError as exc:
            raise DatasetError(f"{table} line {i}: quality {r['quality']!r} is not a number") from exc
        if not 0.0 <= q <= 1.0:
            raise DatasetError(f"{table} line {i}: quality {q} is outside [0, 1]")
        patient = (r.get("patient") or "").strip() or path.stem
        out.append(Recording(path, "labeled", f"lab_{patient}", good=q >= 0.5, quality=q))
    return out
