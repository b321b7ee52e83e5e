"""The installed layout: everything under ``auscultate``, nothing of ours at the top of site-packages.

The wheel is built from this checkout and installed into a temporary folder; a Python started without
``site`` (so the checkout's editable install is not seen) and outside the source tree imports it
from there, with the third-party packages of the test environment behind it.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TOP_FOLDERS = ("adapters", "benchmarks", "estimators", "logs", "planning", "replay", "statemachine")


def _pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_every_package_folder_is_installed_under_auscultate() -> None:
    st = _pyproject()["tool"]["setuptools"]
    listed = set(st["packages"])
    mapping = st["package-dir"]
    on_disk = {"auscultate"}
    for top in TOP_FOLDERS:
        assert mapping[f"auscultate.{top}"] == top
        for init in (ROOT / top).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT).parts
            on_disk.add(".".join(("auscultate", *rel)))
    assert listed == on_disk, f"pyproject lists {sorted(listed ^ on_disk)} wrongly"
    for top in TOP_FOLDERS:  # the source tree's links give tools the installed layout
        link = ROOT / "auscultate" / top
        assert link.is_symlink() and link.resolve() == (ROOT / top).resolve()


def test_no_top_level_imports_of_our_folders_remain() -> None:
    import re

    pat = re.compile(rf"^\s*(from|import) ({'|'.join(TOP_FOLDERS)})(\.|\s|$)", re.M)
    bad = []
    for folder in (*TOP_FOLDERS, "auscultate", "tests"):
        base = ROOT / folder
        for py in base.rglob("*.py"):
            if base.is_symlink():
                continue
            for m in pat.finditer(py.read_text()):
                bad.append(f"{py.relative_to(ROOT)}: {m.group(0).strip()}")
    assert not bad, bad


@pytest.fixture(scope="module")
def installed_wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("wheel")
    # setuptools builds in ROOT/build (ignored by git); a stale copy there would ship removed modules
    shutil.rmtree(ROOT / "build", ignore_errors=True)
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", str(tmp / "dist"), str(ROOT)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    shutil.rmtree(ROOT / "build", ignore_errors=True)
    assert build.returncode == 0, build.stderr[-3000:]
    (wheel,) = (tmp / "dist").glob("auscultate-*.whl")
    target = tmp / "site"
    inst = subprocess.run(
        [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(target), str(wheel)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert inst.returncode == 0, inst.stderr[-3000:]
    return target


def _run_outside(target: Path, code: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    """Python without ``site``: the wheel's folder, then the test environment's third-party packages."""
    purelib = sysconfig.get_paths()["purelib"]
    boot = f"import sys; sys.path[:0] = [{str(target)!r}, {purelib!r}]\n"
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    return subprocess.run(
        [sys.executable, "-S", "-c", boot + code], capture_output=True, text=True, cwd=cwd, env=env, timeout=600
    )


def test_wheel_has_only_auscultate_at_the_top(installed_wheel: Path) -> None:
    ours = {p.name for p in installed_wheel.iterdir() if not p.name.endswith(".dist-info") and p.name != "bin"}
    assert ours == {"auscultate"}
    assert (installed_wheel / "auscultate" / "estimators" / "models" / "heart.joblib").is_file()
    assert (installed_wheel / "auscultate" / "estimators" / "models" / "lung.joblib").is_file()


def test_installed_package_imports_and_old_names_do_not(installed_wheel: Path, tmp_path: Path) -> None:
    code = (
        "import auscultate.statemachine, auscultate.benchmarks as b\n"
        "print(auscultate.statemachine.__file__)\n"
        "print(','.join(b.known()))\n"
        "for name in " + repr(TOP_FOLDERS) + ":\n"
        "    try:\n"
        "        __import__(name)\n"
        "    except ImportError:\n"
        "        continue\n"
        "    print('IMPORTED', name)\n"
    )
    r = _run_outside(installed_wheel, code, tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    lines = r.stdout.splitlines()
    assert lines[0].startswith(str(installed_wheel)), lines[0]
    assert "exam" in lines[1].split(",") and "replay" in lines[1].split(",")
    assert not [ln for ln in lines if ln.startswith("IMPORTED")], lines


def test_exam_runs_from_the_installed_wheel(installed_wheel: Path, tmp_path: Path) -> None:
    out = tmp_path / "session"
    code = (
        "import sys\n"
        f"sys.argv = ['auscultate', 'exam', '--seed', '3', '--set', 'bo.n_max=1', '--rerun', 'none', '--out', {str(out)!r}]\n"
        "from auscultate.cli import main\n"
        "main()\n"
    )
    r = _run_outside(installed_wheel, code, tmp_path)
    assert r.returncode == 0, (r.stdout[-2000:], r.stderr[-3000:])
    text = " ".join((r.stdout + r.stderr).split())  # the console wraps at its width
    assert ": done" in text and "12 auscultations" in text, text[-2000:]
    assert (out / "session.mcap").stat().st_size > 10_000
