"""The cell file: what a good one gives, and one line naming the key for every mistake (also through the CLI)."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from auscultate.adapters.cellfile import CellFileError, MissingExtraError, load_cell_file, require
from auscultate.adapters.safety import SafetyLimits

ROOT = Path(__file__).resolve().parents[1]

GOOD = """
[cell]
name = "lab1"

[arm]
driver = "ur"
host = "192.168.1.10"
tcp_offset = [0.0, 0.0, 0.185, 0.0, 0.0, 0.0]
payload_kg = 0.42
payload_cog = [0.0, 0.0, 0.06]

[safety]
force_limit_n = 12.0
workspace_min = [-0.2, -0.6, 0.0]
workspace_max = [0.9, 0.6, 0.9]

[camera]
driver = "realsense"
serial = 123456789012
frames = 5
extrinsic = [[0, 0, 1, -0.2], [-1, 0, 0, 0.05], [0, -1, 0, 0.9], [0, 0, 0, 1]]
[camera.filters]
decimation = 1
temporal = false

[stethoscope]
driver = "audio"
device = "Eko CORE"
sample_rate = 4000
"""


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "cell.toml"
    p.write_text(text)
    return p


def test_a_good_cell_file(tmp_path):
    c = load_cell_file(_write(tmp_path, GOOD))
    assert c.name == "lab1" and c.real() == ["arm", "camera", "stethoscope"]
    assert c.arm.host == "192.168.1.10" and c.arm.tcp_offset[2] == 0.185 and c.arm.payload_kg == 0.42
    assert c.camera.serial == "123456789012" and c.camera.frames == 5 and c.camera.decimation == 1
    assert not c.camera.temporal and c.camera.spatial  # unset keys keep their defaults
    assert np.allclose(np.array(c.camera.extrinsic)[:3, 3], (-0.2, 0.05, 0.9))
    assert c.stethoscope.device == "Eko CORE" and c.stethoscope.sample_rate == 4000
    assert c.safety.force_limit_n == 12.0 and c.safety.workspace_max == (0.9, 0.6, 0.9)
    assert c.safety.v_max == SafetyLimits().v_max


def test_an_empty_cell_file_is_the_simulated_cell(tmp_path):
    c = load_cell_file(_write(tmp_path, ""))
    assert c.real() == [] and c.safety == SafetyLimits() and c.name is None


@pytest.mark.parametrize(
    "edit, expected",
    [
        (('host = "192.168.1.10"\n', ""), "[arm] host: missing"),
        (('driver = "ur"', 'driver = "kuka"'), "[arm] driver: 'kuka' is not a driver; allowed: sim, ur"),
        (("payload_kg = 0.42", "payload_kg = -1"), "[arm] payload_kg: -1 is out of range"),
        (("payload_kg = 0.42", 'payload_kg = "heavy"'), "[arm] payload_kg: 'heavy' must be a number"),
        (("tcp_offset = [0.0, 0.0, 0.185, 0.0, 0.0, 0.0]", "tcp_offset = [0, 0, 185, 0, 0, 0]"), "[arm] tcp_offset: "),
        (("tcp_offset = [0.0, 0.0, 0.185, 0.0, 0.0, 0.0]", "tcp_offset = [0, 0, 0.185]"), "[arm] tcp_offset: [0, 0, 0.185] must be a list of 6 numbers"),
        (("payload_kg = 0.42", "payload = 0.42"), "[arm] payload: unknown key"),
        (("frames = 5", "frames = 0"), "[camera] frames: 0 is out of range"),
        (("[0, 0, 0, 1]]", "[0, 0, 0, 2]]"), "[camera] extrinsic: the last row must be [0, 0, 0, 1]"),
        (("[[0, 0, 1, -0.2]", "[[0, 0, 2, -0.2]"), "[camera] extrinsic: the upper-left 3x3 block must be a rotation"),
        (("decimation = 1", "decimation = 1.5"), "[camera.filters] decimation: 1.5 must be an integer"),
        (("temporal = false", "temporal = 1"), "[camera.filters] temporal: 1 must be true or false"),
        (('device = "Eko CORE"\n', ""), "[stethoscope] device: missing"),
        (("sample_rate = 4000", "sample_rate = 100"), "[stethoscope] sample_rate: 100 is out of range"),
        (("force_limit_n = 12.0", "force_limit_n = -3"), "[safety] safety limit force_limit_n=-3.0 must be"),
        (("force_limit_n = 12.0", "force_lmit_n = 3"), "[safety] force_lmit_n: unknown key"),
        (("[cell]", "[cel]"), "[cel]: unknown section"),
        (("[cell]", "[cell"), "not a TOML file"),
    ],
)
def test_each_mistake_is_one_line_naming_the_key(tmp_path, edit, expected):
    old, new = edit
    assert old in GOOD
    p = _write(tmp_path, GOOD.replace(old, new, 1))
    with pytest.raises(CellFileError) as ei:
        load_cell_file(p)
    msg = str(ei.value)
    assert "\n" not in msg and msg.startswith(str(p)) and expected in msg, msg


def test_a_missing_file_is_one_line(tmp_path):
    with pytest.raises(CellFileError, match=r"--cell-file .*nope.toml: cannot read it"):
        load_cell_file(tmp_path / "nope.toml")


def test_a_missing_sdk_names_its_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "rtde_control", None)  # what an uninstalled module imports as
    with pytest.raises(MissingExtraError, match=r"pip install 'auscultate\[ur\]'"):
        require("ur")
    monkeypatch.setitem(sys.modules, "sounddevice", None)
    with pytest.raises(MissingExtraError, match=r"pip install 'auscultate\[audio\]'"):
        require("audio")


def _devices(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "auscultate.cli", "devices", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)


def _one_line(r: subprocess.CompletedProcess[str]) -> str:
    assert r.returncode == 2, (r.returncode, r.stderr[-1500:])
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and "Traceback" not in r.stderr, r.stderr
    return lines[0]


def test_devices_cli_refuses_a_bad_cell_file_in_one_line(tmp_path):
    p = _write(tmp_path, GOOD.replace("payload_kg = 0.42", "payload_kg = 9"))
    assert "[arm] payload_kg: 9 is out of range" in _one_line(_devices("--cell-file", str(p)))
    assert "exclude each other" in _one_line(_devices("--sim", "--cell-file", str(p)))
    assert "give --sim" in _one_line(_devices())
    named = tmp_path / "named.toml"
    named.write_text('[cell]\nname = "lab1"\n')
    line = _one_line(_devices("--cell-file", str(named), "--cell", "lab2"))
    assert "[cell] name = 'lab1', but the cell is 'lab2' (--cell)" in line, line


def test_devices_cli_cannot_reach_the_robot_in_one_line(tmp_path):
    """The real ur-rtde client against an address where no robot listens: one line, nothing served."""
    pytest.importorskip("rtde_control", reason="the ur extra is not installed")
    p = _write(tmp_path, '[arm]\ndriver = "ur"\nhost = "127.0.0.1"\n')
    line = _one_line(_devices("--cell-file", str(p), "--listen", "tcp/127.0.0.1:0"))
    assert "arm not served" in line and "127.0.0.1" in line and "Connection refused" in line, line


def test_limits_read_back(tmp_path):
    c = load_cell_file(_write(tmp_path, "[safety]\nmax_travel_past_surface_m = 0.02\n"))
    assert math.isclose(c.safety.max_travel_past_surface_m, 0.02)


def test_the_template_of_cell_init_is_valid_and_its_sections_uncommented_name_real_drivers(tmp_path):
    import re

    from auscultate.adapters.cellfile import cell_file_template

    text = cell_file_template("lab7")
    c = load_cell_file(_write(tmp_path, text))
    assert c.name == "lab7" and c.real() == []  # as written: all simulated
    real = re.sub(r"^# (\[|driver|host|tcp_offset|payload|serial|max_depth|extrinsic|device)", r"\1", text, flags=re.M)
    c = load_cell_file(_write(tmp_path, real))
    assert c.real() == ["arm", "camera", "stethoscope"] and c.arm.host == "192.168.1.10"
