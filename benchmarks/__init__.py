"""The project's benchmarks, one module ``bench_<name>`` each, installed as ``auscultate.benchmarks``.

Each prints a table with ratios against a baseline measured in the same run. Run one with
``auscultate bench NAME`` or ``python -m auscultate.benchmarks.bench_NAME``.
"""

from __future__ import annotations

import importlib
import pkgutil
from types import ModuleType


def known() -> list[str]:
    """The names of the benchmarks (``bench_<name>`` modules of this package), sorted."""
    return sorted(m.name.removeprefix("bench_") for m in pkgutil.iter_modules(__path__) if m.name.startswith("bench_"))


def load(name: str) -> ModuleType:
    """The module ``auscultate.benchmarks.bench_<name>``; ``KeyError`` if there is none."""
    mod = name.replace("-", "_")
    if mod not in {n.replace("-", "_") for n in known()}:
        raise KeyError(name)
    return importlib.import_module(f"{__name__}.bench_{mod}")


#: what ``auscultate bench all`` runs, in this order, with the arguments behind the documented figures
ALL: dict[str, list[str]] = {  # the quick ones first
    "bo_step": [],
    "estimators": [],
    "log": [],
    "abort": [],
    "press": [],
    "replay": [],
    "view": [],
    "devices": [],
    "table1": ["--runs", "50"],
    "registration": [],
    "exam": ["--patients", "20", "--wall-runs", "3"],
    "fleet": ["--logs", "6"],
}


def machine() -> str:
    """One line: CPU model, cores, memory, OS and Python of the machine a benchmark ran on."""
    import os
    import platform

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), cpu)
    except OSError:
        pass
    mem = ""
    try:
        with open("/proc/meminfo") as f:
            kb = int(next(ln.split()[1] for ln in f if ln.startswith("MemTotal")))
        mem = f", {kb / 2**20:.0f} GiB"
    except (OSError, StopIteration, ValueError):
        pass
    load = ""
    try:
        load = f"; load average {os.getloadavg()[0]:.1f} at the start"  # other work on the machine skews timings
    except OSError:
        pass
    return (f"{cpu}, {os.cpu_count()} cores{mem}; {platform.system()} {platform.release()}; "
            f"Python {platform.python_version()}{load}")


def run_captured(name: str, argv: list[str], width: int = 150) -> tuple[int, str]:
    """Run benchmark ``name`` with ``argv``; its exit code and what it printed on stdout (also echoed)."""
    import contextlib
    import io
    import os
    import sys

    mod = load(name)
    buf = io.StringIO()
    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = str(width)  # rich reads the width of a non-terminal from COLUMNS
    try:
        with contextlib.redirect_stdout(buf):
            rc = int(mod.main(list(argv)) or 0)
    finally:
        if old is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = old
    text = buf.getvalue()
    sys.stdout.write(text)
    return rc, text


def markdown_section(name: str, argv: list[str], output: str, when: str, where: str) -> str:
    """The section of ``docs/measured.md`` for one benchmark run."""
    cmd = " ".join(["auscultate bench", name, *argv])
    body = "\n".join(ln.rstrip() for ln in output.strip("\n").splitlines())
    return f"## {name}\n\n`{cmd}`, {when}, on {where}.\n\n```\n{body}\n```\n"


def update_markdown(path: str, name: str, section: str) -> None:
    """Replace benchmark ``name``'s section of the file at ``path`` (or add it), keeping the others."""
    import re
    from pathlib import Path

    p = Path(path)
    head = (
        "# Measured\n\nEvery table here is written by the benchmark that measured it: "
        "`auscultate bench NAME ... --markdown docs/measured.md` replaces that benchmark's section, "
        "`auscultate bench all --markdown docs/measured.md` all of them. Each says when, on what machine "
        "and with which command it ran; timings depend on the machine and its load at the time.\n"
    )
    text = p.read_text() if p.exists() else head
    parts = re.split(r"(?m)^(?=## )", text)
    pre = parts[0]
    sections = {s.split("\n", 1)[0][3:].strip(): s.rstrip("\n") + "\n\n" for s in parts[1:]}
    sections[name] = section.rstrip("\n") + "\n\n"
    order = [n for n in ALL if n in sections] + sorted(n for n in sections if n not in ALL)
    p.write_text(pre.rstrip("\n") + "\n\n" + "".join(sections[n] for n in order).rstrip("\n") + "\n")
