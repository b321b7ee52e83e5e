"""The exam protocol: a typed, validated config (TOML file plus ``--set key=value`` overrides).

Every number of the paper is a default here (Zhu, Smith, Hauser, RA-L 2022):

* BO: EI acquisition, ``N_max = 4`` per region, adequacy threshold 0.5, early stop on (Sec. IV-B-2);
* GP: squared-exponential kernel, length scale 0.02 m (Sec. IV); observation noise ``alpha`` 0.0938
  heart / 0.151 lung (max inter-rater variance); ``Sigma = diag(2.12e-4, 9.77e-5, 0.03)``;
* regions: radius ``R = 0.0389`` m (max registration error, Sec. IV-B-2), voxel 0.01 m (Sec. III-D);
* motion: approach distance ``d_o = 0.08`` m, ``v_max = 0.065`` m/s, ``w_max = 1.0`` rad/s, press
  speed 0.03 m/s, ``F_aus = 7`` N (Sec. III-E); recording 10 s (Sec. III-C).

Invalid values are rejected with a message that names the key and the allowed range.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal


class ConfigError(ValueError):
    """A config file or override is missing, unreadable or out of range."""


def _rng(lo: float | None, hi: float | None, lo_open: bool = False) -> dict[str, Any]:
    return {"range": (lo, hi, lo_open)}


@dataclass(frozen=True)
class BOConfig:
    #: bo: the paper's SPAR-GP BO (Algorithm 1); ro: registration only; bo-revisit: may leave a poor region
    #: and come back; bo-ebp: last reading of a region by expected best of picks; bo-plus: both
    policy: Literal["bo", "ro", "bo-revisit", "bo-ebp", "bo-plus"] = field(
        default="bo", metadata={"choices": ("bo", "ro", "bo-revisit", "bo-ebp", "bo-plus")}
    )
    acquisition: str = field(default="EI", metadata={"choices": ("EI", "UCB")})
    beta: float = field(default=1.0, metadata=_rng(0.0, 10.0))
    prior_mode: Literal["spar", "fixed", "zero"] = field(
        default="spar", metadata={"choices": ("spar", "fixed", "zero")}
    )
    n_max: int = field(default=4, metadata=_rng(1, 50))
    threshold: float = field(default=0.5, metadata=_rng(0.0, 1.0))
    early_stop: bool = True
    length_scale_m: float = field(default=0.02, metadata=_rng(0.001, 0.5, True))
    alpha_heart: float = field(default=0.0938, metadata=_rng(0.0, 1.0, True))
    alpha_lung: float = field(default=0.151, metadata=_rng(0.0, 1.0, True))
    sigma_tx: float = field(default=2.12e-4, metadata=_rng(0.0, 1.0, True))
    sigma_ty: float = field(default=9.77e-5, metadata=_rng(0.0, 1.0, True))
    sigma_c: float = field(default=0.03, metadata=_rng(0.0, 10.0, True))


@dataclass(frozen=True)
class RegistrationConfig:
    voxel_m: float = field(default=0.01, metadata=_rng(0.001, 0.1, True))
    region_radius_m: float = field(default=0.0389, metadata=_rng(0.005, 0.2, True))
    #: width of the negative exponential at each landmark (the paper gives none; calibrated once with the
    #: Table I protocol, see benchmarks/bench_table1.py)
    prior_decay_m: float = field(default=0.02, metadata=_rng(0.001, 0.5, True))
    #: the patient's sex and standing height (m) from the record, when known: registration then uses
    #: references of that sex and stature (planning.body_model.patient_references); 0 = unknown
    patient_sex: Literal["unknown", "male", "female"] = field(
        default="unknown", metadata={"choices": ("unknown", "male", "female")}
    )
    patient_height_m: float = field(default=0.0, metadata=_rng(0.0, 2.3))

    def __post_init__(self) -> None:
        if 0.0 < self.patient_height_m < 1.2:
            raise ConfigError(
                f"registration.patient_height_m: {self.patient_height_m} m is below 1.2 m; give the standing "
                "height in metres, or 0 if unknown"
            )


@dataclass(frozen=True)
class MotionConfig:
    approach_distance_m: float = field(default=0.08, metadata=_rng(0.01, 0.5, True))
    v_max: float = field(default=0.065, metadata=_rng(0.0, 0.25, True))
    w_max: float = field(default=1.0, metadata=_rng(0.0, 3.0, True))
    press_speed: float = field(default=0.03, metadata=_rng(0.0, 0.05, True))
    force_target_n: float = field(default=7.0, metadata=_rng(0.5, 20.0))
    max_travel_m: float = field(default=0.10, metadata=_rng(0.0, 0.2, True))
    hold_s: float = field(default=0.0, metadata=_rng(0.0, 5.0))


@dataclass(frozen=True)
class SafetyConfig:
    """Limits enforced at the arm adapter boundary (``auscultate.adapters.safety.SafeArm``); the clamped command is
    what gets logged. 15 N is far under ISO/TS 15066's 140 N quasi-static chest limit."""

    force_limit_n: float = field(default=15.0, metadata=_rng(1.0, 60.0))
    v_max: float = field(default=0.065, metadata=_rng(0.0, 0.25, True))
    w_max: float = field(default=1.0, metadata=_rng(0.0, 3.0, True))
    press_speed_max: float = field(default=0.03, metadata=_rng(0.0, 0.05, True))
    travel_past_surface_m: float = field(default=0.03, metadata=_rng(0.0, 0.1))
    wrench_timeout_s: float = field(default=0.2, metadata=_rng(0.001, 5.0))
    review_timeout_s: float = field(default=600.0, metadata=_rng(1.0, 86400.0))


@dataclass(frozen=True)
class RecordingConfig:
    seconds: float = field(default=10.0, metadata=_rng(1.0, 60.0))
    sample_rate: int = field(default=4000, metadata=_rng(1000, 48000))
    rerecord_silent: int = field(default=1, metadata=_rng(0, 5))


@dataclass(frozen=True)
class ExamConfig:
    """The whole protocol. ``phases`` lists ``side:structure`` in exam order."""

    phases: tuple[str, ...] = field(
        default=("front:heart", "front:lung", "back:lung"),
        metadata={"choices_each": ("front:heart", "front:lung", "back:lung")},
    )
    autonomy: Literal["auto", "supervised", "step"] = field(
        default="auto", metadata={"choices": ("auto", "supervised", "step")}
    )
    bo: BOConfig = field(default_factory=BOConfig)
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    recording: RecordingConfig = field(default_factory=RecordingConfig)

    def __post_init__(self) -> None:
        _check_motion_within_safety(self.motion, self.safety)

    # ------------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))

    def sha256(self) -> str:
        return hashlib.sha256(self.to_json().encode()).hexdigest()

    def alpha(self, structure: str) -> float:
        return self.bo.alpha_heart if structure == "heart" else self.bo.alpha_lung

    def sigma_theta(self) -> tuple[float, float, float]:
        return (self.bo.sigma_tx, self.bo.sigma_ty, self.bo.sigma_c)


def _check_motion_within_safety(mc: MotionConfig, sc: SafetyConfig) -> None:
    """Refuse a motion setting that the safety layer (``adapters/safety.py``, ``SafeArm``) would clamp: the
    exam would silently press or move less than the protocol says. The press target may be at most the
    force limit less the safety layer's margin (``SafetyLimits.force_margin_n``)."""
    from auscultate.adapters.safety import SafetyLimits

    margin = SafetyLimits.force_margin_n
    f_max = sc.force_limit_n - margin
    if mc.force_target_n > f_max:
        raise ConfigError(
            f"motion.force_target_n: {mc.force_target_n} N is above {f_max:g} N, the most the safety layer lets a "
            f"press aim for (safety.force_limit_n {sc.force_limit_n:g} N less a {margin:g} N margin); "
            "lower the target or raise safety.force_limit_n"
        )
    for key, v, lim_key, lim in (
        ("v_max", mc.v_max, "v_max", sc.v_max),
        ("w_max", mc.w_max, "w_max", sc.w_max),
        ("press_speed", mc.press_speed, "press_speed_max", sc.press_speed_max),
    ):
        if v > lim:
            raise ConfigError(
                f"motion.{key}: {v} is above safety.{lim_key} {lim:g}, which the safety layer would clamp it to; "
                f"lower motion.{key} or raise safety.{lim_key}"
            )


# ---------------------------------------------------------------------------------------- building
def _short(value: Any) -> str:
    """``repr(value)``, cut to 40 characters (a 5000-digit value does not fill the error line)."""
    r = repr(value)
    return r if len(r) <= 40 else f"{r[:37]}... ({len(r)} characters)"


def _coerce(key: str, hint: Any, value: Any, meta: Any) -> Any:
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a table of settings")
        return _build(hint, value, key + ".")  # type: ignore[arg-type]
    if origin is tuple:
        if isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()]
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise ConfigError(f"{key}: expected a list of strings")
        allowed = meta.get("choices_each")
        if allowed:
            bad = [v for v in value if v not in allowed]
            if bad or not value or len(set(value)) != len(value):
                raise ConfigError(
                    f"{key}: {value!r} is not allowed; use distinct items of {', '.join(allowed)}"
                )
        return tuple(value)
    if hint is bool:
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {_short(value)}")
        return value
    if hint in (int, float):
        if isinstance(value, str):
            try:
                value = int(value) if hint is int else float(value)
            except ValueError:
                raise ConfigError(f"{key}: expected a number, got {_short(value)}") from None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {_short(value)}")
        if isinstance(value, float) and not math.isfinite(value):
            # NaN passes every comparison (nan < lo is false) and inf is not TOML: refuse both here
            raise ConfigError(f"{key}: {value} is not a finite number; give a number in range")
        if hint is int and isinstance(value, float) and not value.is_integer():
            raise ConfigError(f"{key}: expected an integer, got {_short(value)}")
        if hint is float and isinstance(value, int) and abs(value) > 1e300:
            raise ConfigError(f"{key}: {value} is too large")
        value = hint(value)
        rng = meta.get("range")
        if rng:
            lo, hi, lo_open = rng
            if (lo is not None and (value < lo or (lo_open and value == lo))) or (
                hi is not None and value > hi
            ):
                left = "(" if lo_open else "["
                shown = value if abs(value) < 1e20 else (
                    f"{value:.3g}" if isinstance(value, float) else f"an integer of {len(str(abs(value)))} digits"
                )
                raise ConfigError(f"{key}: {shown} is out of range; allowed {left}{lo}, {hi}]")
        return value
    # str / Literal
    if not isinstance(value, str):
        raise ConfigError(f"{key}: expected a string, got {_short(value)}")
    choices = meta.get("choices")
    if choices and value not in choices:
        raise ConfigError(f"{key}: {value!r} is not allowed; use one of {', '.join(choices)}")
    return value


def _build(cls: type, data: dict[str, Any], prefix: str = "") -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(
            f"unknown setting {prefix}{unknown[0]}; known: {', '.join(prefix + k for k in fields)}"
        )
    kwargs = {k: _coerce(prefix + k, hints[k], v, fields[k].metadata) for k, v in data.items()}
    return cls(**kwargs)


def _set_path(data: dict[str, Any], key: str, value: str) -> None:
    parts = key.split(".")
    cur = data
    for p in parts[:-1]:
        nxt = cur.setdefault(p, {})
        if not isinstance(nxt, dict):
            raise ConfigError(f"{key}: {p} is not a table")
        cur = nxt
    cur[parts[-1]] = value


def parse_overrides(items: list[str]) -> list[tuple[str, str]]:
    out = []
    for it in items:
        if "=" not in it:
            raise ConfigError(f"--set {it!r}: expected key=value, e.g. --set bo.n_max=3")
        k, v = it.split("=", 1)
        if not k.strip():
            raise ConfigError(f"--set {it!r}: empty key")
        out.append((k.strip(), v.strip()))
    return out


def load_config(
    path: Path | None = None, overrides: list[str] | None = None, base: dict[str, Any] | None = None
) -> ExamConfig:
    """Defaults, then the TOML file, then ``key=value`` overrides; validated as a whole."""
    data: dict[str, Any] = dict(base or {})
    if path is not None:
        try:
            text = Path(path).read_text()
        except FileNotFoundError:
            raise ConfigError(f"config file {path} does not exist") from None
        except (OSError, UnicodeDecodeError) as e:
            raise ConfigError(f"config file {path} cannot be read ({e.__class__.__name__})") from None
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"config file {path} is not valid TOML: {e}") from None
    for k, v in parse_overrides(overrides or []):
        _set_path(data, k, v)
    return _build(ExamConfig, data)  # type: ignore[no-any-return]


def config_from_json(text: str) -> ExamConfig:
    """Rebuild a config from the JSON recorded in a log's metadata."""
    data = json.loads(text)
    if isinstance(data.get("phases"), list):
        data["phases"] = list(data["phases"])
    return _build(ExamConfig, data)  # type: ignore[no-any-return]


def to_toml(cfg: ExamConfig) -> str:
    """The config as TOML (``auscultate config`` prints it as a starting point)."""
    d = cfg.to_dict()
    lines = []
    for k, v in d.items():
        if not isinstance(v, dict):
            lines.append(f"{k} = {json.dumps(list(v) if isinstance(v, tuple) else v)}")
    for k, v in d.items():
        if isinstance(v, dict):
            lines.append(f"\n[{k}]")
            for kk, vv in v.items():
                lines.append(f"{kk} = {json.dumps(vv)}")
    return "\n".join(lines) + "\n"
