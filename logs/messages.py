"""Every message of the system, for the log and the Zenoh wire alike.

Three kinds:

* ``request`` — what the exam asks a device (also logged, as the command actually sent after the
  safety layer clamped it);
* ``input`` — what the world said: device replies, device faults, operator actions;
* ``decision`` — what the exam computed: transitions, registration, plans, BO choices, estimates.

Replay answers every request with the logged input and compares every decision.
Type names are stable; bump ``version`` and register an upcaster when a payload changes.
Poses are ``(x, y, z, qx, qy, qz, qw)`` in the robot base frame, metres; the tool z axis is the
stethoscope axis (pointing into the patient when pressing).
"""

from __future__ import annotations

from dataclasses import field
from typing import Any, Literal

import numpy as np

from auscultate.logs.codec import Message, message, register_upcaster
from auscultate.logs.vocabulary import Side, StateName, Structure

Pose7 = tuple[float, float, float, float, float, float, float]
Vec3 = tuple[float, float, float]


# =============================================================================== requests (commands)
@message("arm.home", 1, "request")
class HomeRequest(Message):
    v_max: float
    w_max: float


@message("arm.move_linear", 1, "request")
class MoveLinearRequest(Message):
    """Cartesian straight-line move of the stethoscope frame to ``pose`` under speed limits."""

    pose: Pose7
    v_max: float
    w_max: float
    purpose: str = "approach"


@message("arm.press", 1, "request")
class PressRequest(Message):
    """Impedance-controlled approach along ``direction`` (unit, into the body) until the force along it
    reaches ``force_target``; stop with a fault past ``force_limit`` or ``max_travel`` (m)."""

    direction: Vec3
    speed: float
    force_target: float
    force_limit: float
    max_travel: float
    hold_s: float = 0.0


@message("arm.retract", 1, "request")
class RetractRequest(Message):
    """Move back along ``direction`` (unit, out of the body) by ``distance`` at ``speed``."""

    direction: Vec3
    distance: float
    speed: float


@message("arm.stop", 1, "request")
class StopRequest(Message):
    reason: str


@message("camera.scan", 1, "request")
class ScanRequest(Message):
    side: Side


@message("stethoscope.record", 1, "request")
class RecordRequest(Message):
    seconds: float
    structure: Structure


# ====================================================================================== device inputs
@message("arm.move_result", 1, "input")
class MoveResult(Message):
    """Reply to home / move_linear / retract."""

    ok: bool
    pose: Pose7
    duration_s: float
    joints: tuple[float, ...] = ()
    detail: str = ""


@message("arm.press_result", 1, "input")
class PressResult(Message):
    contact: bool
    force_n: float
    travel_m: float
    duration_s: float
    pose: Pose7
    trace_t: np.ndarray  # (T,) seconds since press start
    trace_force: np.ndarray  # (T,) N, measured force along the press direction
    trace_depth: np.ndarray  # (T,) m, indentation (0 before contact)
    reason: Literal["reached", "force_limit", "max_travel", "no_contact", "stopped"] = "reached"


@message("arm.stopped", 1, "input")
class Stopped(Message):
    pose: Pose7
    detail: str = ""


@message("arm.state", 1, "input")
class ArmState(Message):
    """A sample of the state stream: joint positions and the wrench at the tool."""

    joints: tuple[float, ...]
    pose: Pose7
    wrench: tuple[float, float, float, float, float, float]
    in_contact: bool = False
    t_ns: int = 0  # sample time on the device's clock (the watchdog checks its age)


@message("arm.wrench_history", 1, "input")
class WrenchHistory(Message):
    """The arm's state stream as the exam received it during one step (``phase``: a press, the hold while
    recording, a retract), decimated to blocks of ``block_s`` (50 Hz by default) so that no peak is lost:
    per block its start time ``t_s`` (s, the exam's clock), the number of samples ``n``, the force
    magnitude ``|F|`` (N) as its minimum, maximum and mean, the mean wrench (Fx, Fy, Fz, Tx, Ty, Tz) and
    the tool pose of the block's last sample. ``samples``: every sample received; ``peak_n`` the largest
    ``|F|`` of them (also the largest block maximum)."""

    phase: Literal["press", "record", "retract"]
    block_s: float
    samples: int
    peak_n: float
    t_s: np.ndarray  # (K,) float64
    n: np.ndarray  # (K,) int32
    force_min: np.ndarray  # (K,) float32
    force_max: np.ndarray  # (K,) float32
    force_mean: np.ndarray  # (K,) float32
    wrench: np.ndarray  # (K, 6) float32
    pose: np.ndarray  # (K, 7) float32
    in_contact: np.ndarray  # (K,) bool: any sample of the block in contact


@message("camera.point_cloud", 1, "input")
class PointCloud(Message):
    """A depth scan in the robot base frame (metres)."""

    side: Side
    points: np.ndarray  # (N, 3) float32
    normals: np.ndarray  # (N, 3) float32, or shape (0, 3) when unknown
    camera_pose: Pose7
    device_id: str


@message("stethoscope.audio", 1, "input")
class Audio(Message):
    samples: np.ndarray  # (N,) float32 mono in [-1, 1]
    sample_rate: int
    device_id: str
    structure: Structure = "heart"


@message("device.fault", 1, "input")
class DeviceFault(Message):
    """A device did not do what was asked: timeout, liveliness lost, refused, internal fault."""

    device: str
    kind: str  # "timeout", "lost", "unreachable", "force_limit", "malformed", "empty", ...
    detail: str
    request: str = ""


@message("device.identity", 1, "input")
class DeviceIdentity(Message):
    device: str
    implementation: str
    device_id: str
    detail: str = ""


@message("operator.review", 1, "input")
class ReviewDecision(Message):
    side: Side
    decision: Literal["accept", "reject", "manual"]
    landmarks: dict[str, Vec3] = field(default_factory=dict)  # manual landmarks (scan frame)
    operator: str = "auto"


@message("operator.abort", 1, "input")
class AbortRequest(Message):
    reason: str
    operator: str = "operator"


@message("operator.pause", 1, "input")
class PauseRequest(Message):
    paused: bool
    operator: str = "operator"


@message("operator.confirm", 1, "input")
class ConfirmPress(Message):
    """In ``step`` autonomy the operator confirms (or skips) each press."""

    accept: bool
    operator: str = "operator"


# ============================================================================================ decisions
@message("exam.started", 1, "decision")
class ExamStarted(Message):
    seed: int
    config_sha256: str
    patient: str  # pseudonymous id
    autonomy: str
    plan: tuple[str, ...]  # e.g. ("front:heart", "front:lung", "back:lung")
    policy: str


@message("exam.transition", 1, "decision")
class Transition(Message):
    trigger: str
    source: StateName
    dest: StateName
    phase: str = ""  # e.g. "front:heart"


@message("exam.trigger_rejected", 1, "decision")
class TriggerRejected(Message):
    trigger: str
    state: StateName
    error: str


@message("exam.registration", 1, "decision")
class Registration(Message):
    side: Side
    landmarks: dict[str, Vec3]
    body_frame: np.ndarray  # (4, 4)
    fitness: float
    residual_m: float
    verdict: Literal["good", "doubtful"]
    reasons: tuple[str, ...]
    reference: str
    source: Literal["auto", "manual"] = "auto"


@message("exam.plan", 1, "decision")
class RegionPlan(Message):
    """The candidate points of one phase (structure on a side), its regions and the prior map."""

    side: Side
    structure: Structure
    points: np.ndarray  # (N, 3) candidate points, scan frame
    normals: np.ndarray  # (N, 3)
    xy: np.ndarray  # (N, 2) coronal coordinates
    prior: np.ndarray  # (N,) prior mean mu_o
    region_names: tuple[str, ...]
    region_indices: tuple[tuple[int, ...], ...]
    landmarks_xy: tuple[tuple[float, float], ...]


@message("exam.location_selected", 1, "decision")
class LocationSelected(Message):
    structure: Structure
    side: Side
    region: str
    attempt: int
    index: int
    point: Vec3
    normal: Vec3
    acquisition: str
    value: float
    theta: Vec3


@message("exam.approach_planned", 1, "decision")
class ApproachPlanned(Message):
    region: str
    attempt: int
    approach_pose: Pose7
    contact_pose: Pose7
    reachable: bool
    detail: str = ""


@message("exam.quality_estimated", 4, "decision")
class QualityEstimated(Message):
    """One recording's estimate. ``side`` (version 3): the side of the body it was recorded on.
    ``windows``: each window's score in time order when the estimator scores by windows (the heart
    model: 3 s windows, the quality is their lower quartile; version 2); ``features``: the whole
    recording's, or with windows each feature's median over them. ``model`` (version 4): the model that
    scored it, ``<file name>@sha256:<hex>`` of its model file (the metadata's ``provenance`` lists
    them); empty when unknown (a log written before version 4, or an estimator without a file)."""

    structure: Structure
    side: Side
    region: str
    attempt: int
    index: int
    quality: float
    flags: tuple[str, ...]
    features: dict[str, float]
    windows: tuple[float, ...] = ()
    model: str = ""


register_upcaster("exam.quality_estimated", 1, lambda d: {**d, "windows": []})
register_upcaster("exam.quality_estimated", 3, lambda d: {**d, "model": ""})


def _quality_side_from_region(d: dict[str, Any]) -> dict[str, Any]:
    """Version 2 has no side. Its region is a landmark name, and the only landmarks on the back are
    the ``lung-back-*`` ones (``planning.types.BACK_LANDMARKS``; a test checks the rule against them)."""
    return {**d, "side": "back" if str(d["region"]).startswith("lung-back-") else "front"}


register_upcaster("exam.quality_estimated", 2, _quality_side_from_region)


@message("exam.posterior", 1, "decision")
class Posterior(Message):
    structure: Structure
    side: Side
    theta: Vec3
    mean: np.ndarray  # (N,) over the phase's candidates
    std: np.ndarray  # (N,)
    observed: tuple[int, ...]


@message("exam.region_done", 1, "decision")
class RegionDone(Message):
    structure: Structure
    side: Side
    region: str
    reason: str
    attempts: int
    best_index: int | None
    best_quality: float | None
    best_point: Vec3 | None


@message("exam.attempt_skipped", 1, "decision")
class AttemptSkipped(Message):
    region: str
    attempt: int
    index: int
    reason: str


@message("exam.safety", 1, "decision")
class SafetyAction(Message):
    """The safety layer changed a command (clamped) or stopped the exam (watchdog)."""

    action: Literal["clamped", "watchdog", "refused"]
    detail: str
    request: str = ""


@message("exam.done", 1, "decision")
class ExamDone(Message):
    regions: int
    auscultations: int
    sim_time_s: float


@message("exam.aborted", 2, "decision")
class ExamAborted(Message):
    """How an abort ended. ``stethoscope_off``: the arm confirmed it off the patient (a retract or home
    done, or its state showing no contact); ``alarm`` (version 2): empty, or what the operator must do
    because the stethoscope may still be on the patient."""

    reason: str
    state: StateName
    stethoscope_off: bool
    homed: bool
    alarm: str = ""


register_upcaster("exam.aborted", 1, lambda d: {**d, "alarm": ""})


@message("exam.note", 1, "decision")
class Note(Message):
    """A free-text log line (shown in Rerun's text log and Foxglove's log panel)."""

    level: Literal["debug", "info", "warning", "error"]
    text: str


REQUEST_TYPES = (
    HomeRequest,
    MoveLinearRequest,
    PressRequest,
    RetractRequest,
    StopRequest,
    ScanRequest,
    RecordRequest,
)
RETRACTING_REQUESTS = (RetractRequest, HomeRequest)
