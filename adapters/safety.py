"""Safety limits enforced at the adapter boundary, and the wrench/liveliness watchdog.

:class:`SafeArm` wraps any :class:`~auscultate.adapters.contracts.Arm`. Every request passes through it on its way to
the arm, and it changes or refuses requests so that the arm is never asked for more than the
:class:`SafetyLimits` allow:

* Cartesian speed ``v_max`` (m/s) and angular speed ``w_max`` (rad/s) of ``home`` / ``move_linear`` /
  ``retract`` are clamped to the limits (paper, Sec. III-E: ``v_max = 0.065`` m/s, ``w_max = 1.0`` rad/s);
* the press speed is clamped to ``press_speed_max`` (paper: ``s = 0.03`` m/s), the press force limit to
  ``force_limit_n`` (15 N by default, far under the 140 N quasi-static limit for the chest in ISO/TS 15066,
  Table A.2) and the force target to ``min(force_limit, force_limit_n - force_margin_n)`` (the margin, 3 N
  by default, leaves room for the impedance controller's overshoot, so that a press to the target does not
  trip the limit);
* the press travel is clamped so that the stethoscope cannot go more than ``max_travel_past_surface_m``
  past the *expected* skin surface: ``max_travel <= d_surface + max_travel_past_surface_m`` where
  ``d_surface = min(max(0, (p_contact - p_now) . u), d_o)`` is the distance to the planned contact point
  along the press direction ``u`` (given with :meth:`SafeArm.expect_contact`), at most the approach
  distance ``d_o = approach_distance_m`` (the paper's 0.08 m; a press that starts farther away ends without
  contact rather than travelling on), and ``d_o`` itself when no contact point was given;
* a pose outside the workspace box (robot base frame), or any non-finite number, is refused with
  :class:`~auscultate.adapters.contracts.DeviceFault` (``kind="workspace"`` / ``"invalid_request"``) and nothing is sent;
  a retract that would leave the box is shortened to end on its boundary;
* a press reply whose force trace exceeds the force limit, or whose indentation exceeds the travel limit,
  makes SafeArm stop the arm first and then raise :class:`ForceLimitExceeded` /
  :class:`TravelLimitExceeded` (both ``DeviceFault``; the reply is kept on the exception for the log).

Every change is reported with ``on_action(SafetyAction(...))`` and every request that is actually sent is
reported with ``on_command(request)`` *before* it is sent, so the exam logs the clamped command, not the
requested one (the habit of lerobot's ``ensure_safe_goal_position``). With ``on_reply`` every reply of the arm is
reported as soon as it arrives, *before* SafeArm acts on it, so a log keeps causal order: a press reply
over the force limit comes before the stop and the refusal it causes. ``stop`` is never changed, refused
or serialised behind a running motion: it can be called from another thread while ``press`` blocks.

:func:`check_request` is the refusing twin of SafeArm's clamps (the device server uses it: a request outside
the limits is refused, never changed); :func:`sample_violation` / :class:`StreamWatch` check each arm state
sample for a force over the limit or a pose outside the box (the exam and the device server watch the
stream with them).

:class:`Watchdog` is pure logic on injected timestamps: it says when to abort because no wrench sample
arrived for longer than ``wrench_timeout_s`` while in contact, or because a device's liveliness was lost.

:class:`AbortWatcher` (devices that block in real time, i.e. over Zenoh) cuts the exam's waiting device call
short the moment the operator aborts, so the exam's abort path starts at once; ``auscultate bench abort``
measures it through ``auscultate exam``'s own path.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from auscultate.adapters.contracts import (
    Arm,
    ArmState,
    DeviceError,
    DeviceFault,
    Operator,
    OperatorInput,
    Wrapper,
)
from auscultate.logs.codec import Message
from auscultate.logs.messages import (
    AbortRequest,
    HomeRequest,
    MoveLinearRequest,
    MoveResult,
    Pose7,
    PressRequest,
    PressResult,
    RetractRequest,
    SafetyAction,
    Stopped,
    StopRequest,
    Vec3,
)

__all__ = [
    "AbortWatcher",
    "ForceLimitExceeded",
    "SafeArm",
    "SafetyConfigError",
    "SafetyLimits",
    "StreamWatch",
    "TravelLimitExceeded",
    "Watchdog",
    "check_request",
    "ray_box_exit",
    "sample_violation",
]

_M = TypeVar("_M", bound=Message)

#: ISO/TS 15066:2016, Annex A, Table A.2: permissible quasi-static contact force on the chest.
ISO_TS_15066_CHEST_QUASI_STATIC_N = 140.0

#: a press travel within this of the limit is not clamped (the reached pose is off by IK tolerance)
TRAVEL_TOLERANCE_M = 1e-4


class SafetyConfigError(ValueError):
    """A safety limit was set to a value that cannot be enforced (negative, NaN, empty box...)."""


class ForceLimitExceeded(DeviceFault):
    """The press trace went past the force limit; the arm was stopped before this was raised."""

    kind = "force_limit"

    def __init__(self, detail: str, result: PressResult) -> None:
        super().__init__("arm", detail, kind="force_limit")
        self.result = result


class TravelLimitExceeded(DeviceFault):
    """The indentation went past the travel limit; the arm was stopped before this was raised."""

    kind = "travel_limit"

    def __init__(self, detail: str, result: PressResult) -> None:
        super().__init__("arm", detail, kind="travel_limit")
        self.result = result


def _finite(*xs: float) -> bool:
    return all(isinstance(x, (int, float)) and math.isfinite(x) for x in xs)


@dataclass(frozen=True)
class SafetyLimits:
    """Limits enforced by :class:`SafeArm` and :class:`Watchdog`.

    Defaults: the paper's motion parameters (Sec. III-E), a 15 N force limit (about a tenth of ISO/TS 15066's
    140 N quasi-static chest limit, twice the paper's 7 N auscultation force; targets up to 12 N), 3 cm past the expected
    surface (the stethoscope's foam and soft tissue; the paper's press stops at 7 N within a few mm), and a
    workspace box of the reach of a UR5e-class arm (0.85 m) above its mounting plane. A real cell sets the
    box to the volume around the patient chair.
    """

    force_limit_n: float = 15.0
    max_travel_past_surface_m: float = 0.03
    v_max: float = 0.065
    w_max: float = 1.0
    press_speed_max: float = 0.03
    workspace_min: tuple[float, float, float] = (-0.85, -0.85, -0.05)
    workspace_max: tuple[float, float, float] = (0.85, 0.85, 1.0)
    wrench_timeout_s: float = 0.2
    approach_distance_m: float = 0.08
    force_margin_n: float = 3.0

    def __post_init__(self) -> None:
        positive = {
            "force_limit_n": self.force_limit_n,
            "max_travel_past_surface_m": self.max_travel_past_surface_m,
            "v_max": self.v_max,
            "w_max": self.w_max,
            "press_speed_max": self.press_speed_max,
            "wrench_timeout_s": self.wrench_timeout_s,
        }
        for name, v in positive.items():
            if not _finite(v) or v <= 0:
                raise SafetyConfigError(f"safety limit {name}={v!r} must be a positive finite number")
        if not _finite(self.approach_distance_m) or self.approach_distance_m < 0:
            raise SafetyConfigError(
                f"safety limit approach_distance_m={self.approach_distance_m!r} must be a finite number >= 0"
            )
        if not _finite(self.force_margin_n) or not 0 <= self.force_margin_n < self.force_limit_n:
            raise SafetyConfigError(
                f"force_margin_n={self.force_margin_n!r} must be >= 0 and below force_limit_n={self.force_limit_n}"
            )
        if self.force_limit_n > ISO_TS_15066_CHEST_QUASI_STATIC_N:
            raise SafetyConfigError(
                f"force_limit_n={self.force_limit_n} N is above ISO/TS 15066's {ISO_TS_15066_CHEST_QUASI_STATIC_N} N "
                "quasi-static chest limit; choose a value well under it (default 15 N)"
            )
        for name, box in (("workspace_min", self.workspace_min), ("workspace_max", self.workspace_max)):
            if len(box) != 3 or not _finite(*box):
                raise SafetyConfigError(f"{name}={box!r} must be three finite numbers (x, y, z in metres)")
        if not all(lo < hi for lo, hi in zip(self.workspace_min, self.workspace_max, strict=True)):
            raise SafetyConfigError(
                f"workspace box is empty: workspace_min={self.workspace_min} must be below "
                f"workspace_max={self.workspace_max} on every axis"
            )

    def in_workspace(self, p: Sequence[float] | np.ndarray) -> bool:
        """Whether position ``p`` (x, y, z) lies inside the closed workspace box."""
        return all(
            lo <= x <= hi for x, lo, hi in zip(p[:3], self.workspace_min, self.workspace_max, strict=True)
        )

    @property
    def force_target_max_n(self) -> float:
        """The highest press force target: the force limit less the controller-overshoot margin."""
        return self.force_limit_n - self.force_margin_n

    @property
    def press_travel_max_m(self) -> float:
        """The longest press travel: the approach distance to the surface plus the travel past it."""
        return self.approach_distance_m + self.max_travel_past_surface_m

    @classmethod
    def from_config(cls, cfg: Any) -> SafetyLimits:
        """The limits of an exam protocol (``ExamConfig``: its ``safety`` and ``motion`` sections)."""
        sc, mc = cfg.safety, cfg.motion
        return cls(
            force_limit_n=sc.force_limit_n,
            max_travel_past_surface_m=sc.travel_past_surface_m,
            v_max=sc.v_max,
            w_max=sc.w_max,
            press_speed_max=sc.press_speed_max,
            wrench_timeout_s=sc.wrench_timeout_s,
            approach_distance_m=mc.approach_distance_m,
        )


#: a request number within this (relative) of a limit is at the limit, not over it
LIMIT_RTOL = 1e-9


def _over(value: float, limit: float) -> bool:
    return value > limit * (1.0 + LIMIT_RTOL)


def check_request(
    limits: SafetyLimits, req: Message, position: Sequence[float] | np.ndarray | None
) -> tuple[str, str] | None:
    """The limit that arm request ``req`` breaks, as ``(kind, detail)``, or ``None`` when it is within them.

    Refuses (it never changes a request; that is :class:`SafeArm`'s job): non-finite or non-positive
    numbers (``kind="invalid_request"``); and with ``kind="limit"``: speeds over ``v_max`` / ``w_max``
    (home, move_linear, retract) or ``press_speed_max`` (press); a press ``force_limit`` over
    ``force_limit_n`` or ``force_target`` over :attr:`SafetyLimits.force_target_max_n`; a press
    ``max_travel`` over :attr:`SafetyLimits.press_travel_max_m`; a move target, or the end of a press or
    retract line from ``position`` (the tool's position now; ``None``: unknown, the end is not checked),
    outside the workspace box. ``stop`` is never refused. The detail names the limit and the value.
    """
    lim = limits
    box = f"{lim.workspace_min}..{lim.workspace_max}"
    if isinstance(req, (HomeRequest, MoveLinearRequest)):
        if not _finite(req.v_max, req.w_max) or req.v_max <= 0 or req.w_max <= 0:
            return "invalid_request", f"v_max={req.v_max}, w_max={req.w_max} must be positive and finite"
        if _over(req.v_max, lim.v_max):
            return "limit", f"v_max={req.v_max:g} m/s is over the cell's limit v_max={lim.v_max:g} m/s"
        if _over(req.w_max, lim.w_max):
            return "limit", f"w_max={req.w_max:g} rad/s is over the cell's limit w_max={lim.w_max:g} rad/s"
        if isinstance(req, MoveLinearRequest):
            if len(req.pose) != 7 or not _finite(*req.pose):
                return "invalid_request", f"pose {req.pose!r} must be seven finite numbers"
            if not lim.in_workspace(req.pose):
                p = req.pose
                return "limit", f"workspace: target ({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) m is outside the box {box}"
        return None
    if isinstance(req, PressRequest):
        u = _unit(req.direction)
        nums = (req.speed, req.force_target, req.force_limit, req.max_travel, req.hold_s)
        if u is None or not _finite(*nums) or min(req.speed, req.force_target, req.force_limit, req.max_travel) <= 0:
            return "invalid_request", (
                f"direction={req.direction!r}, speed={req.speed}, force_target={req.force_target}, "
                f"force_limit={req.force_limit}, max_travel={req.max_travel} must be finite, non-zero and positive"
            )
        if req.hold_s < 0:
            return "invalid_request", f"hold_s={req.hold_s} must be >= 0"
        if _over(req.speed, lim.press_speed_max):
            return "limit", f"press speed={req.speed:g} m/s is over the cell's limit press_speed_max={lim.press_speed_max:g} m/s"
        if _over(req.force_limit, lim.force_limit_n):
            return "limit", f"force_limit={req.force_limit:g} N is over the cell's force limit {lim.force_limit_n:g} N"
        if _over(req.force_target, lim.force_target_max_n):
            return "limit", (
                f"force_target={req.force_target:g} N is over the cell's target limit {lim.force_target_max_n:g} N "
                f"(force limit {lim.force_limit_n:g} N less a {lim.force_margin_n:g} N margin)"
            )
        if req.max_travel > lim.press_travel_max_m + TRAVEL_TOLERANCE_M:
            return "limit", (
                f"max_travel={req.max_travel:g} m is over the cell's press travel limit {lim.press_travel_max_m:g} m "
                f"(approach {lim.approach_distance_m:g} m + {lim.max_travel_past_surface_m:g} m past the surface)"
            )
        return _line_end(lim, position, u, req.max_travel, "press", box)
    if isinstance(req, RetractRequest):
        u = _unit(req.direction)
        if u is None or not _finite(req.distance, req.speed) or req.distance < 0 or req.speed <= 0:
            return "invalid_request", (
                f"retract direction={req.direction!r}, distance={req.distance}, speed={req.speed} must be finite, "
                "with a non-zero direction, distance >= 0 and speed > 0"
            )
        if _over(req.speed, lim.v_max):
            return "limit", f"retract speed={req.speed:g} m/s is over the cell's limit v_max={lim.v_max:g} m/s"
        return _line_end(lim, position, u, req.distance, "retract", box)
    return None


def _line_end(
    lim: SafetyLimits, position: Sequence[float] | np.ndarray | None, u: np.ndarray, length: float, what: str, box: str
) -> tuple[str, str] | None:
    if position is None:
        return None
    p = np.asarray(position[:3], dtype=float)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        return None
    end = p + length * u
    if lim.in_workspace(end):
        return None
    return "limit", (
        f"workspace: the {what} line ends at ({end[0]:.3f}, {end[1]:.3f}, {end[2]:.3f}) m, outside the box {box}"
    )


def sample_violation(limits: SafetyLimits, st: ArmState) -> str | None:
    """What is wrong with a state sample: a force over ``force_limit_n`` (whether or not the sample says it
    is in contact), a pose outside the workspace box, or a non-finite number; ``None`` when all is well."""
    w = st.wrench[:3]
    if len(st.wrench) < 3 or not _finite(*w) or len(st.pose) < 3 or not _finite(*st.pose[:3]):
        return f"state sample at t={st.t_ns / 1e9:.3f} s has a non-finite wrench or pose"
    f = math.sqrt(sum(float(x) * float(x) for x in w))
    if _over(f, limits.force_limit_n):
        return (
            f"force {f:.2f} N at t={st.t_ns / 1e9:.3f} s is over the force limit {limits.force_limit_n:g} N"
            + (" (in contact)" if st.in_contact else "")
        )
    if not limits.in_workspace(st.pose):
        p = st.pose
        return (
            f"pose ({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) m at t={st.t_ns / 1e9:.3f} s is outside the workspace box "
            f"{limits.workspace_min}..{limits.workspace_max}"
        )
    return None


class StreamWatch:
    """Watches every arm state sample (``feed``, from any thread) and latches the first one that breaks the
    limits (:func:`sample_violation`): :attr:`tripped` is its reason, :attr:`sample` the sample. ``feed``
    never blocks and never raises; the owner checks :attr:`tripped` and acts (the exam aborts)."""

    def __init__(self, limits: SafetyLimits, on_trip: Callable[[str], None] | None = None) -> None:
        self.limits = limits
        self.on_trip = on_trip  # called once, on the feeding thread, with the reason (e.g. cut a call short)
        self._lock = threading.Lock()
        self.tripped: str | None = None
        self.sample: ArmState | None = None
        self.samples = 0

    def feed(self, st: ArmState) -> None:
        why = sample_violation(self.limits, st)
        first = False
        with self._lock:
            self.samples += 1
            if why is not None and self.tripped is None:
                self.tripped, self.sample = why, st
                first = True
        if first and why is not None and self.on_trip is not None:
            try:
                self.on_trip(why)
            except Exception:  # noqa: BLE001, S110 - feed never raises; the owner still sees tripped
                pass


_Move = TypeVar("_Move", HomeRequest, MoveLinearRequest)


def _unit(v: Sequence[float]) -> np.ndarray | None:
    a = np.asarray(v, dtype=float)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        return None
    n = float(np.linalg.norm(a))
    if n < 1e-9:
        return None
    return a / n


def ray_box_exit(p: np.ndarray, u: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """Largest ``t >= 0`` with ``p + t u`` inside the box ``[lo, hi]`` (``p`` inside): slab method."""
    t = math.inf
    for i in range(3):
        if u[i] > 1e-12:
            t = min(t, (hi[i] - p[i]) / u[i])
        elif u[i] < -1e-12:
            t = min(t, (lo[i] - p[i]) / u[i])
    return max(t, 0.0)


class SafeArm(Wrapper[Arm], Arm):
    """An :class:`Arm` that enforces :class:`SafetyLimits` on every request to ``inner`` (see module doc).

    ``on_action`` receives a :class:`SafetyAction` for each clamp or refusal; ``on_command`` receives each
    request exactly as it is sent to ``inner`` (after clamping), before it is sent; ``on_reply`` (optional)
    each reply of ``inner`` as it arrives, before SafeArm checks it (a refusal of a reply comes after it).
    """

    def __init__(
        self,
        inner: Arm,
        limits: SafetyLimits,
        on_action: Callable[[SafetyAction], None],
        on_command: Callable[[Message], None],
        on_reply: Callable[[Message], None] | None = None,
    ) -> None:
        self.inner = inner
        self.limits = limits
        self._on_action = on_action
        self._on_command = on_command
        self._on_reply = on_reply
        self._contact: np.ndarray | None = None

    def _reply(self, r: _M) -> _M:
        if self._on_reply is not None:
            self._on_reply(r)
        return r

    def expect_contact(self, contact_pose: Pose7 | Vec3 | None) -> None:
        """Set (or clear with ``None``) the planned contact point used by the travel limit of the next presses."""
        if contact_pose is None:
            self._contact = None
            return
        p = np.asarray(contact_pose[:3], dtype=float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise SafetyConfigError(
                f"expected contact point {contact_pose!r} must have three finite coordinates"
            )
        self._contact = p

    # ------------------------------------------------------------------------------- helpers
    def _clamped(self, req: Message, changes: list[str]) -> None:
        if changes:
            self._on_action(SafetyAction(action="clamped", detail="; ".join(changes), request=req.TYPE))

    def _refuse(self, req: Message, kind: str, detail: str) -> DeviceFault:
        self._on_action(SafetyAction(action="refused", detail=detail, request=req.TYPE))
        return DeviceFault("arm", f"safety layer refused {req.TYPE}: {detail}", kind=kind)

    def _speeds(self, req: HomeRequest | MoveLinearRequest, changes: list[str]) -> tuple[float, float]:
        if not _finite(req.v_max, req.w_max) or req.v_max <= 0 or req.w_max <= 0:
            raise self._refuse(
                req,
                "invalid_request",
                f"speed limits v_max={req.v_max}, w_max={req.w_max} must be positive and finite",
            )
        v, w = req.v_max, req.w_max
        if v > self.limits.v_max:
            changes.append(f"v_max {v:g} -> {self.limits.v_max:g} m/s")
            v = self.limits.v_max
        if w > self.limits.w_max:
            changes.append(f"w_max {w:g} -> {self.limits.w_max:g} rad/s")
            w = self.limits.w_max
        return v, w

    def _current_position(self) -> np.ndarray | None:
        try:
            p = np.asarray(self.inner.state().pose[:3], dtype=float)
        except Exception:  # noqa: BLE001 - a missing state sample only disables the geometric refinements
            return None
        return p if p.shape == (3,) and np.all(np.isfinite(p)) else None

    # ------------------------------------------------------------------------------- commands
    def _send_clamped(self, req: _Move, call: Callable[[_Move], MoveResult]) -> MoveResult:
        """Clamp the speeds of ``req`` (logged), log the command and send it with ``call``."""
        changes: list[str] = []
        v, w = self._speeds(req, changes)
        sent = req.replace(v_max=v, w_max=w) if changes else req
        self._clamped(req, changes)
        self._on_command(sent)
        return self._reply(call(sent))

    def home(self, req: HomeRequest) -> MoveResult:
        return self._send_clamped(req, self.inner.home)

    def move_linear(self, req: MoveLinearRequest) -> MoveResult:
        pose = req.pose
        if len(pose) != 7 or not _finite(*pose):
            raise self._refuse(req, "invalid_request", f"pose {pose!r} must be seven finite numbers")
        q = np.asarray(pose[3:], dtype=float)
        if abs(float(np.linalg.norm(q)) - 1.0) > 1e-3:
            raise self._refuse(
                req, "invalid_request", f"orientation quaternion {tuple(q)} is not unit length"
            )
        if not self.limits.in_workspace(pose):
            raise self._refuse(
                req,
                "workspace",
                f"target position ({pose[0]:.3f}, {pose[1]:.3f}, {pose[2]:.3f}) m is outside the workspace box "
                f"{self.limits.workspace_min}..{self.limits.workspace_max}",
            )
        return self._send_clamped(req, self.inner.move_linear)

    def press(self, req: PressRequest) -> PressResult:
        lim = self.limits
        u = _unit(req.direction)
        if u is None:
            raise self._refuse(
                req, "invalid_request", f"press direction {req.direction!r} is not a finite non-zero vector"
            )
        nums = (req.speed, req.force_target, req.force_limit, req.max_travel, req.hold_s)
        if (
            not _finite(*nums)
            or req.speed <= 0
            or req.force_target <= 0
            or req.force_limit <= 0
            or req.max_travel <= 0
        ):
            raise self._refuse(
                req,
                "invalid_request",
                f"speed={req.speed}, force_target={req.force_target}, force_limit={req.force_limit}, "
                f"max_travel={req.max_travel} must be positive and finite",
            )
        if req.hold_s < 0:
            raise self._refuse(req, "invalid_request", f"hold_s={req.hold_s} must be >= 0")
        changes: list[str] = []
        direction = tuple(float(x) for x in u)
        if not np.allclose(u, np.asarray(req.direction, dtype=float)):
            changes.append("direction normalised to unit length")
        speed, f_lim, f_tgt, travel = req.speed, req.force_limit, req.force_target, req.max_travel
        if speed > lim.press_speed_max:
            changes.append(f"speed {speed:g} -> {lim.press_speed_max:g} m/s")
            speed = lim.press_speed_max
        if f_lim > lim.force_limit_n:
            changes.append(f"force_limit {f_lim:g} -> {lim.force_limit_n:g} N")
            f_lim = lim.force_limit_n
        f_tgt_max = min(f_lim, lim.force_limit_n - lim.force_margin_n)
        if f_tgt > f_tgt_max:
            changes.append(
                f"force_target {f_tgt:g} -> {f_tgt_max:g} N (force limit less a {lim.force_margin_n:g} N margin "
                "for controller overshoot)"
            )
            f_tgt = f_tgt_max
        d_surface = lim.approach_distance_m
        p_now = self._current_position() if self._contact is not None else None
        if self._contact is not None and p_now is not None:
            d_surface = min(max(0.0, float(np.dot(self._contact - p_now, u))), lim.approach_distance_m)
        travel_max = d_surface + lim.max_travel_past_surface_m
        if travel > travel_max + TRAVEL_TOLERANCE_M:  # sub-0.1 mm differences are the reached pose's IK error
            changes.append(
                f"max_travel {travel:g} -> {travel_max:g} m ({d_surface:.3f} m to the expected surface "
                f"+ {lim.max_travel_past_surface_m:g} m)"
            )
            travel = travel_max
        sent = PressRequest(
            direction=direction,  # type: ignore[arg-type]
            speed=speed,
            force_target=f_tgt,
            force_limit=f_lim,
            max_travel=travel,
            hold_s=req.hold_s,
        )
        self._clamped(req, changes)
        self._on_command(sent)
        result = self._reply(self.inner.press(sent))
        self._check_press(result, f_lim)
        return result

    def _check_press(self, result: PressResult, f_lim: float) -> None:
        force = np.asarray(result.trace_force, dtype=float)
        depth = np.asarray(result.trace_depth, dtype=float)
        finite = bool(np.all(np.isfinite(force))) and _finite(result.force_n)
        peak = max(float(np.max(force)) if force.size and finite else -math.inf, float(result.force_n))
        if not finite or peak > f_lim or result.reason == "force_limit":
            if not finite:
                detail = f"press force reading is not finite (force_n={result.force_n}); arm stopped"
            else:
                detail = f"press force peaked at {peak:.2f} N (limit {f_lim:g} N, arm reason {result.reason!r}); arm stopped"
            detail += self._emergency_stop(f"force limit: {detail}")
            self._on_action(SafetyAction(action="refused", detail=detail, request=result.TYPE))
            raise ForceLimitExceeded(detail, result)
        max_depth = float(np.max(depth)) if depth.size else 0.0
        if depth.size and not np.all(np.isfinite(depth)):
            max_depth = math.inf
        if max_depth > self.limits.max_travel_past_surface_m:
            detail = (
                f"indentation reached {max_depth:.4f} m past the surface, over the "
                f"{self.limits.max_travel_past_surface_m:g} m limit; arm stopped"
            )
            detail += self._emergency_stop(f"travel limit: {detail}")
            self._on_action(SafetyAction(action="refused", detail=detail, request=result.TYPE))
            raise TravelLimitExceeded(detail, result)

    def _emergency_stop(self, reason: str) -> str:
        """Stop the arm; return ``""`` or, when the stop itself failed, a note for the fault's detail (the
        limit fault is raised either way, with the trace, and the exam's abort path stops again)."""
        req = StopRequest(reason=reason)
        self._on_command(req)
        try:
            self._reply(self.inner.stop(req))
        except DeviceError as e:
            return f" (the stop failed: {e})"
        return ""

    def retract(self, req: RetractRequest) -> MoveResult:
        u = _unit(req.direction)
        if u is None or not _finite(req.distance, req.speed) or req.distance < 0 or req.speed <= 0:
            raise self._refuse(
                req,
                "invalid_request",
                f"retract direction={req.direction!r}, distance={req.distance}, speed={req.speed} must be finite, "
                "with a non-zero direction, distance >= 0 and speed > 0",
            )
        changes: list[str] = []
        if not np.allclose(u, np.asarray(req.direction, dtype=float)):
            changes.append("direction normalised to unit length")
        speed, distance = req.speed, req.distance
        if speed > self.limits.v_max:
            changes.append(f"speed {speed:g} -> {self.limits.v_max:g} m/s")
            speed = self.limits.v_max
        p = self._current_position()
        if p is not None and self.limits.in_workspace(p):
            t_exit = ray_box_exit(
                p, u, np.asarray(self.limits.workspace_min), np.asarray(self.limits.workspace_max)
            )
            if distance > t_exit:
                changes.append(f"distance {distance:g} -> {t_exit:g} m (workspace boundary)")
                distance = t_exit
        sent = RetractRequest(direction=tuple(float(x) for x in u), distance=distance, speed=speed)  # type: ignore[arg-type]
        self._clamped(req, changes)
        self._on_command(sent)
        return self._reply(self.inner.retract(sent))

    def stop(self, req: StopRequest) -> Stopped:
        """Pass ``stop`` through unchanged, at once (no lock: callable while another call blocks)."""
        self._on_command(req)
        return self._reply(self.inner.stop(req))

    def state(self) -> ArmState:
        return self.inner.state()

    def subscribe(self, callback: Callable[[ArmState], None]) -> None:
        self.inner.subscribe(callback)


@dataclass
class Watchdog:
    """Wrench-sample and liveliness watchdog on injected timestamps (no wall clock).

    ``check(now, in_contact)`` returns a reason to abort when

    * a device's liveliness was reported lost (:meth:`lost`) and not restored, or
    * ``in_contact`` and ``now - t_ref > timeout``, where ``t_ref`` is the time of the latest
      :meth:`feed` (a wrench sample), or, when none arrived yet, the first ``check`` that saw contact.

    Timestamps are nanoseconds of the exam's clock; a sample older than the latest one is ignored.
    """

    timeout_s: float = 0.2
    _last_ns: int | None = None
    _contact_since_ns: int | None = None
    _lost: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not _finite(self.timeout_s) or self.timeout_s <= 0:
            raise SafetyConfigError(f"watchdog timeout {self.timeout_s!r} s must be a positive finite number")

    @classmethod
    def from_limits(cls, limits: SafetyLimits) -> Watchdog:
        return cls(timeout_s=limits.wrench_timeout_s)

    def feed(self, t_ns: int) -> None:
        """A wrench sample stamped ``t_ns`` arrived."""
        if self._last_ns is None or t_ns > self._last_ns:
            self._last_ns = int(t_ns)

    def lost(self, device: str, detail: str = "") -> None:
        """A device's liveliness token disappeared."""
        self._lost[device] = detail

    def restored(self, device: str) -> None:
        """A device's liveliness token is back."""
        self._lost.pop(device, None)

    @property
    def last_sample_ns(self) -> int | None:
        return self._last_ns

    def check(self, now_ns: int, in_contact: bool) -> str | None:
        """Return the reason to abort now, or ``None`` when all is well."""
        if self._lost:
            dev, detail = next(iter(self._lost.items()))
            return f"liveliness of {dev} lost" + (f" ({detail})" if detail else "")
        if not in_contact:
            self._contact_since_ns = None
            return None
        if self._contact_since_ns is None:
            self._contact_since_ns = int(now_ns)
        ref = self._last_ns if self._last_ns is not None else self._contact_since_ns
        gap_s = (now_ns - ref) / 1e9
        if gap_s > self.timeout_s:
            if self._last_ns is None:
                return f"no wrench sample for {gap_s:.2f} s while in contact (limit {self.timeout_s:.2f} s; none received)"
            return f"no wrench sample for {gap_s:.2f} s while in contact (limit {self.timeout_s:.2f} s)"
        return None


class AbortWatcher(Wrapper[Operator], Operator):
    """An :class:`Operator` wrapper that cuts the exam's device call in flight short when the operator aborts.

    A background thread polls ``inner`` every ``poll_s`` seconds and keeps the messages for the exam:
    ``poll()`` returns every message of ``inner`` in order, the abort included. On the first
    :class:`AbortRequest` it calls ``on_abort(reason)`` after queueing it: the device link's ``interrupt``
    (:attr:`auscultate.adapters.contracts.Devices.interrupt`), so that a call the exam is blocked in (a press,
    a 10 s recording) ends at once with a ``safety_stop`` fault; the exam then finds the abort in the
    operator's messages and runs its own abort path (stop, retract, home), every command logged on its thread.

    :func:`auscultate.adapters.factory.make_devices` wraps the operator of Zenoh devices in it. Not for
    simulated devices: their calls do not block in real time, and the exam polls between them. ``inner.poll``
    must be thread-safe (the console's and the Zenoh inbox's are). A failing ``on_abort`` is kept in
    :attr:`abort_error`; the exam still sees the abort on its next poll.
    """

    def __init__(self, inner: Operator, on_abort: Callable[[str], None], poll_s: float = 0.001) -> None:
        if not _finite(poll_s) or poll_s <= 0:
            raise SafetyConfigError(
                f"abort watcher poll period {poll_s!r} s must be a positive finite number"
            )
        self.inner = inner
        self.on_abort = on_abort
        self.poll_s = poll_s
        self._lock = threading.Lock()
        self._queue: list[OperatorInput] = []
        self._halt = threading.Event()
        self._thread: threading.Thread | None = None
        self.aborted: AbortRequest | None = None
        self.abort_error: Exception | None = None
        human_wait = getattr(inner, "wait", None)
        if callable(human_wait):  # an operator that is a person: the exam waits for real (see Exam._wait_for)
            self.wait: Callable[[float], None] = human_wait

    def connect(self) -> None:
        self.inner.connect()
        if self._thread is None:
            self._halt.clear()
            self._thread = threading.Thread(target=self._run, name="abort-watcher", daemon=True)
            self._thread.start()

    def disconnect(self) -> None:
        self._halt.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        self.inner.disconnect()

    def _take(self) -> None:
        msgs = self.inner.poll()
        if not msgs:
            return
        first_abort = None
        with self._lock:
            self._queue.extend(msgs)
            if self.aborted is None:
                first_abort = next((m for m in msgs if isinstance(m, AbortRequest)), None)
                self.aborted = first_abort
        if first_abort is not None:
            try:
                self.on_abort(f"operator abort: {first_abort.reason}")
            except Exception as e:  # noqa: BLE001 - the watcher must keep handing messages on
                self.abort_error = e

    def _run(self) -> None:
        while not self._halt.wait(self.poll_s):
            try:
                self._take()
            except DeviceError:
                continue  # a lost operator link must not kill the watcher; the exam sees it on poll()

    def poll(self) -> list[OperatorInput]:
        if self._thread is None:  # not started: behave as the plain operator (and still call on_abort)
            self._take()
        with self._lock:
            out, self._queue = self._queue, []
        return out

    def show(self, status: dict[str, object]) -> None:
        self.inner.show(status)
