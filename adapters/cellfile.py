"""The cell file (TOML): which driver serves each device of a real cell, and how (``docs/real-cell.md``).

``auscultate devices --cell-file cell.toml`` reads it. Every section is optional; a device whose section is
missing (or says ``driver = "sim"``) stays simulated, so a real stethoscope with the simulated arm works.

.. code-block:: toml

    [arm]
    driver = "ur"                 # UR e-series over ur-rtde (pip install 'auscultate[ur]')
    host = "192.168.1.10"
    tcp_offset = [0.0, 0.0, 0.185, 0.0, 0.0, 0.0]   # flange -> stethoscope: x y z (m), rotation vector (rad)
    payload_kg = 0.42
    payload_cog = [0.0, 0.0, 0.06]                  # m, in the flange frame
    acceleration = 0.5            # moveL tool acceleration, m/s^2 (the request gives the speeds)
    joint_acceleration = 1.0      # moveJ, rad/s^2
    home_joints = [...]           # 6 joint angles, rad (default: the simulated arm's home)
    stream_hz = 125               # state stream into the device server (>= 100)

    [safety]                      # the device server's limits (SafetyLimits), all optional
    force_limit_n = 15.0
    workspace_min = [-0.2, -0.6, 0.0]
    workspace_max = [0.9, 0.6, 0.9]

    [camera]
    driver = "realsense"          # Intel RealSense over pyrealsense2 (pip install 'auscultate[realsense]')
    serial = "123456789012"       # optional with one camera attached
    width = 848
    height = 480
    fps = 30
    frames = 8                    # depth frames averaged per scan
    extrinsic = [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]   # base <- camera, 4x4, metres
    [camera.filters]
    decimation = 2                # 1 = off
    spatial = true
    temporal = true
    hole_filling = 1              # 0 fill from left, 1 farthest, 2 nearest; -1 = off

    [stethoscope]
    driver = "audio"              # any audio-class input over sounddevice (pip install 'auscultate[audio]')
    device = "Eko"                # name substring or index of the input device
    sample_rate = 4000            # the rate delivered to the exam (the protocol's)
    native_rate = 0               # the device's own rate; 0 = its default
    channels = 1

Drivers that check the real SDKs without a device: ``[camera] driver = "realsense-software"`` (the simulated
patient's depth frames through a pyrealsense2 software device; ``extrinsic`` places that camera, default
1 m in front of the chest; ``max_depth_m`` default 1.6 m) and ``[stethoscope] driver = "audio-loopback"``
(the simulated chest sound played into the PulseAudio null sink ``sink`` and recorded from its monitor).

Every mistake is one :class:`CellFileError` line naming the key (``cell.toml: [arm] host: ...``).
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from auscultate.adapters.safety import SafetyConfigError, SafetyLimits

__all__ = [
    "ArmSpec",
    "AudioSpec",
    "CameraSpec",
    "CellFile",
    "CellFileError",
    "MissingExtraError",
    "cell_file_template",
    "cell_from_flags",
    "load_cell_file",
    "require",
]


class CellFileError(ValueError):
    """A cell file that cannot be used; the message names the file and the key."""


class MissingExtraError(CellFileError):
    """A driver's SDK is not installed; the message names the extra to install."""


#: driver -> (import name, extra)
_SDKS = {"ur": ("rtde_control", "ur"), "realsense": ("pyrealsense2", "realsense"), "audio": ("sounddevice", "audio")}


def require(driver: str) -> Any:
    """Import the SDK of ``driver`` or raise :class:`MissingExtraError` naming the extra to install."""
    import importlib

    mod, extra = _SDKS[driver]
    try:
        return importlib.import_module(mod)
    except (ImportError, OSError) as e:  # sounddevice raises OSError when the PortAudio library is missing
        raise MissingExtraError(
            f"the {driver} driver needs {mod} ({e}); install it with: pip install 'auscultate[{extra}]'"
        ) from None


@dataclass(frozen=True)
class ArmSpec:
    driver: str = "sim"
    host: str = ""
    tcp_offset: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    payload_kg: float = 0.0
    payload_cog: tuple[float, ...] = (0.0, 0.0, 0.0)
    acceleration: float = 0.5
    joint_acceleration: float = 1.0
    home_joints: tuple[float, ...] | None = None
    stream_hz: float = 125.0
    contact_threshold_n: float = 2.0


@dataclass(frozen=True)
class CameraSpec:
    driver: str = "sim"
    serial: str = ""
    width: int = 848
    height: int = 480
    fps: int = 30
    frames: int = 8
    max_depth_m: float = 0.0
    extrinsic: tuple[tuple[float, ...], ...] = tuple(tuple(r) for r in np.eye(4).tolist())
    decimation: int = 2
    spatial: bool = True
    temporal: bool = True
    hole_filling: int = 1


@dataclass(frozen=True)
class AudioSpec:
    driver: str = "sim"
    device: str | int = ""
    sample_rate: int = 4000
    native_rate: int = 0
    channels: int = 1
    sink: str = "auscultate_loopback"


@dataclass(frozen=True)
class CellFile:
    path: Path
    name: str | None = None
    arm: ArmSpec = field(default_factory=ArmSpec)
    camera: CameraSpec = field(default_factory=CameraSpec)
    stethoscope: AudioSpec = field(default_factory=AudioSpec)
    safety: SafetyLimits = field(default_factory=SafetyLimits)

    def describe(self) -> dict[str, dict[str, str]]:
        """Per device, the cell file's entry as the device server reports it (the file, its SHA-256, the
        device's section as JSON); the exam writes it into its log's metadata with the device identities."""
        import dataclasses
        import hashlib
        import json

        try:
            sha = hashlib.sha256(self.path.read_bytes()).hexdigest()
        except OSError:
            sha = ""
        out = {}
        for dev in ("arm", "camera", "stethoscope"):
            out[dev] = {"cell_file": str(self.path), "cell_file_sha256": sha,
                        "cell_spec": json.dumps(dataclasses.asdict(getattr(self, dev)), sort_keys=True)}
        out["arm"]["cell_safety"] = json.dumps(dataclasses.asdict(self.safety), sort_keys=True)
        return out

    def real(self) -> list[str]:
        """The devices served by a real driver."""
        return [d for d in ("arm", "camera", "stethoscope") if getattr(self, d).driver != "sim"]


# --------------------------------------------------------------------------------------- checking
class _Section:
    def __init__(self, path: Path, name: str, table: Any) -> None:
        if not isinstance(table, dict):
            raise CellFileError(f"{path}: [{name}] must be a table")
        self.path, self.name, self.t = path, name, dict(table)

    def err(self, key: str, msg: str) -> CellFileError:
        return CellFileError(f"{self.path}: [{self.name}] {key}: {msg}")

    def get(self, key: str, default: Any, check: Callable[[Any], Any]) -> Any:
        if key not in self.t:
            return default
        v = self.t.pop(key)
        try:
            return check(v)
        except (TypeError, ValueError) as e:
            raise self.err(key, str(e)) from None

    def done(self, allowed: list[str]) -> None:
        if self.t:
            k = sorted(self.t)[0]
            raise self.err(k, f"unknown key; allowed: {', '.join(allowed)}")


def _num(lo: float, hi: float, *, integer: bool = False, lo_open: bool = False) -> Callable[[Any], Any]:
    def check(v: Any) -> Any:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not isinstance(v, int)):
            raise TypeError(f"{v!r} must be {'an integer' if integer else 'a number'}")
        if not math.isfinite(v) or v < lo or v > hi or (lo_open and v == lo):
            raise ValueError(f"{v!r} is out of range; allowed {'(' if lo_open else '['}{lo:g}, {hi:g}]")
        return int(v) if integer else float(v)

    return check


def _vec(n: int, bound: float) -> Callable[[Any], tuple[float, ...]]:
    def check(v: Any) -> tuple[float, ...]:
        if not isinstance(v, list) or len(v) != n:
            raise TypeError(f"{v!r} must be a list of {n} numbers")
        return tuple(_num(-bound, bound)(x) for x in v)

    return check


def _str(v: Any) -> str:
    if not isinstance(v, str) or not v.strip():
        raise TypeError(f"{v!r} must be a non-empty string")
    return v.strip()


def _serial(v: Any) -> str:
    if isinstance(v, int) and not isinstance(v, bool) and v >= 0:
        return str(v)
    return _str(v)


def _bool(v: Any) -> bool:
    if not isinstance(v, bool):
        raise TypeError(f"{v!r} must be true or false")
    return v


def _extrinsic(v: Any) -> tuple[tuple[float, ...], ...]:
    if not isinstance(v, list) or len(v) != 4 or not all(isinstance(r, list) and len(r) == 4 for r in v):
        raise TypeError("must be a 4x4 matrix (a list of 4 rows of 4 numbers), base <- camera")
    m = np.array([[_num(-100.0, 100.0)(x) for x in r] for r in v], dtype=np.float64)
    if not np.allclose(m[3], [0, 0, 0, 1], atol=1e-9):
        raise ValueError("the last row must be [0, 0, 0, 1]")
    r = m[:3, :3]
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-4) or np.linalg.det(r) < 0:
        raise ValueError("the upper-left 3x3 block must be a rotation (orthonormal, det +1, to 1e-4)")
    return tuple(tuple(float(x) for x in row) for row in m)


def _driver(s: _Section, allowed: tuple[str, ...]) -> str:
    def check(v: Any) -> str:
        if v not in allowed:
            raise ValueError(f"{v!r} is not a driver; allowed: {', '.join(allowed)}")
        return str(v)

    return s.get("driver", "sim", check)


def _arm(path: Path, table: Any) -> ArmSpec:
    s = _Section(path, "arm", table)
    drv = _driver(s, ("sim", "ur"))
    d = ArmSpec()
    spec = ArmSpec(
        driver=drv,
        host=s.get("host", "", _str),
        tcp_offset=s.get("tcp_offset", d.tcp_offset, _vec(6, 2 * math.pi)),
        payload_kg=s.get("payload_kg", d.payload_kg, _num(0.0, 5.0)),
        payload_cog=s.get("payload_cog", d.payload_cog, _vec(3, 0.5)),
        acceleration=s.get("acceleration", d.acceleration, _num(0.0, 2.0, lo_open=True)),
        joint_acceleration=s.get("joint_acceleration", d.joint_acceleration, _num(0.0, 3.0, lo_open=True)),
        home_joints=s.get("home_joints", None, _vec(6, 2 * math.pi)),
        stream_hz=s.get("stream_hz", d.stream_hz, _num(100.0, 500.0)),
        contact_threshold_n=s.get("contact_threshold_n", d.contact_threshold_n, _num(0.0, 10.0, lo_open=True)),
    )
    s.done([f.name for f in fields(ArmSpec)])
    if drv == "ur" and not spec.host:
        raise s.err("host", "missing; give the robot's IP address or host name (driver = \"ur\")")
    if abs(spec.tcp_offset[2]) > 0.5 or max(abs(x) for x in spec.tcp_offset[:3]) > 0.5:
        raise s.err("tcp_offset", f"{list(spec.tcp_offset[:3])} m is over 0.5 m from the flange; give metres")
    return spec


def _camera(path: Path, table: Any) -> CameraSpec:
    s = _Section(path, "camera", table)
    drv = _driver(s, ("sim", "realsense", "realsense-software"))
    d = CameraSpec()
    filt = _Section(path, "camera.filters", s.t.pop("filters", {}))
    spec = CameraSpec(
        driver=drv,
        serial=s.get("serial", "", _serial),
        width=s.get("width", d.width, _num(16, 4096, integer=True)),
        height=s.get("height", d.height, _num(16, 4096, integer=True)),
        fps=s.get("fps", d.fps, _num(1, 300, integer=True)),
        frames=s.get("frames", d.frames, _num(1, 60, integer=True)),
        max_depth_m=s.get("max_depth_m", d.max_depth_m, _num(0.0, 10.0)),
        extrinsic=s.get("extrinsic", d.extrinsic, _extrinsic),
        decimation=filt.get("decimation", d.decimation, _num(1, 8, integer=True)),
        spatial=filt.get("spatial", d.spatial, _bool),
        temporal=filt.get("temporal", d.temporal, _bool),
        hole_filling=filt.get("hole_filling", d.hole_filling, _num(-1, 2, integer=True)),
    )
    s.done(["driver", "serial", "width", "height", "fps", "frames", "max_depth_m", "extrinsic", "filters"])
    filt.done(["decimation", "spatial", "temporal", "hole_filling"])
    return spec


def _stethoscope(path: Path, table: Any) -> AudioSpec:
    s = _Section(path, "stethoscope", table)
    drv = _driver(s, ("sim", "audio", "audio-loopback"))
    d = AudioSpec()

    def device(v: Any) -> str | int:
        if isinstance(v, int) and not isinstance(v, bool):
            if v < 0:
                raise ValueError(f"{v} must be a device index >= 0")
            return v
        return _str(v)

    spec = AudioSpec(
        driver=drv,
        device=s.get("device", "", device),
        sample_rate=s.get("sample_rate", d.sample_rate, _num(1000, 48000, integer=True)),
        native_rate=s.get("native_rate", d.native_rate, _num(0, 384000, integer=True)),
        channels=s.get("channels", d.channels, _num(1, 8, integer=True)),
        sink=s.get("sink", d.sink, _sink),
    )
    s.done([f.name for f in fields(AudioSpec)])
    if drv == "audio" and spec.device == "":
        raise s.err("device", "missing; give the input device's name (or part of it) or index "
                    "(`python -m sounddevice` lists them)")
    return spec


def _sink(v: Any) -> str:
    name = _str(v)
    if not all(c.isalnum() or c in "_-." for c in name):
        raise ValueError(f"{name!r}: a PulseAudio sink name is letters, digits, '_', '-' and '.'")
    return name


def _safety(path: Path, table: Any) -> SafetyLimits:
    s = _Section(path, "safety", table)
    known = {f.name: f for f in fields(SafetyLimits)}
    kw: dict[str, Any] = {}
    for k in list(s.t):
        if k not in known:
            continue
        if k.startswith("workspace_"):
            kw[k] = s.get(k, None, _vec(3, 5.0))
        else:
            kw[k] = s.get(k, None, _num(-1e6, 1e6))
    s.done(sorted(known))
    try:
        return SafetyLimits(**kw)
    except SafetyConfigError as e:
        raise CellFileError(f"{path}: [safety] {e}") from None


def cell_from_flags(arm: str | None, camera: str | None, stethoscope: str | None) -> CellFile:
    """The cell of ``auscultate devices --arm sim|ur:HOST --camera sim|realsense[:SERIAL]|realsense-software
    --stethoscope sim|audio[:NAME]|audio-loopback`` (a device not named is simulated; defaults otherwise)."""
    def split(flag: str, v: str, allowed: tuple[str, ...]) -> tuple[str, str]:
        drv, _, arg = v.strip().partition(":")  # not a phase: DRIVER:ADDRESS
        if drv not in allowed:
            raise CellFileError(f"--{flag} {v!r}: {drv!r} is not a driver; use {' | '.join(allowed)}")
        return drv, arg.strip()

    a, c, s = ArmSpec(), CameraSpec(), AudioSpec()
    if arm is not None:
        drv, host = split("arm", arm, ("sim", "ur"))
        if drv == "ur" and not host:
            raise CellFileError(f"--arm {arm!r}: give the robot's address, e.g. --arm ur:192.168.1.10")
        a = ArmSpec(driver=drv, host=host)
    if camera is not None:
        drv, serial = split("camera", camera, ("sim", "realsense", "realsense-software"))
        c = CameraSpec(driver=drv, serial=serial)
    if stethoscope is not None:
        drv, name = split("stethoscope", stethoscope, ("sim", "audio", "audio-loopback"))
        if drv == "audio" and not name:
            raise CellFileError(f"--stethoscope {stethoscope!r}: give the input's name or index, e.g. --stethoscope "
                                "audio:Eko (`python -m sounddevice` lists them)")
        s = AudioSpec(driver=drv, device=int(name) if name.isdigit() else name)
    return CellFile(path=Path("<command line>"), arm=a, camera=c, stethoscope=s)


def cell_file_template(cell: str) -> str:
    """A cell file to start from (``auscultate cell init`` writes it as ``cell.toml``): valid as it is
    (every device simulated); uncomment a section to serve a real device (docs/hardware.md)."""
    return f'''# The cell file of cell {cell} (docs/real-cell.md, docs/hardware.md).
# As written, every device is simulated; uncomment a section to serve a real one:
#   auscultate devices --cell-file cell.toml --tls THIS_FOLDER --listen tls/HOST:7447
# then check the cell with: auscultate exam --connect tls/HOST:7447 --tls THIS_FOLDER --dry-run

[cell]
name = "{cell}"

[safety]                       # the device server's limits (defaults: the exam protocol's)
force_limit_n = 15.0
max_travel_past_surface_m = 0.03

# [arm]
# driver = "ur"
# host = "192.168.1.10"
# tcp_offset = [0.0, 0.0, 0.185, 0.0, 0.0, 0.0]   # flange -> chest piece: x y z (m), rotation vector (rad)
# payload_kg = 0.42
# payload_cog = [0.0, 0.0, 0.06]

# [camera]
# driver = "realsense"          # or "realsense-software": the simulated patient through the SDK
# serial = "123456789012"
# max_depth_m = 1.6
# extrinsic = [[0, 0, 1, -0.2], [-1, 0, 0, 0.05], [0, -1, 0, 0.9], [0, 0, 0, 1]]   # base <- camera

# [stethoscope]
# driver = "audio"              # or "audio-loopback": the simulated sound through PulseAudio
# device = "Eko"
'''


def load_cell_file(path: Path | str) -> CellFile:
    """Read and check a cell file; :class:`CellFileError` (one line, naming the key) on any mistake."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise CellFileError(f"--cell-file {p}: cannot read it ({e.strerror or e})") from None
    try:
        doc = tomllib.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise CellFileError(f"{p}: not a TOML file ({e})") from None
    unknown = sorted(set(doc) - {"cell", "arm", "camera", "stethoscope", "safety"})
    if unknown:
        raise CellFileError(f"{p}: [{unknown[0]}]: unknown section; allowed: cell, arm, camera, stethoscope, safety")
    name = None
    if "cell" in doc:
        c = _Section(p, "cell", doc["cell"])
        name = c.get("name", None, _str)
        c.done(["name"])
    return CellFile(
        path=p,
        name=name,
        arm=_arm(p, doc.get("arm", {})),
        camera=_camera(p, doc.get("camera", {})),
        stethoscope=_stethoscope(p, doc.get("stethoscope", {})),
        safety=_safety(p, doc.get("safety", {})),
    )

