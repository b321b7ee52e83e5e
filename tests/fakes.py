"""Scripted test fakes for the device contracts and the exam's computational parts.

They are small but honest: the fake arm tracks whether the stethoscope touches the patient (a plane
at z = 0), the fake stethoscope returns a tone whose level follows a known quality field, and the
fake components compute real (if simple) regions and choices, so the exam's decisions depend on the
inputs as they would with the real parts.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from auscultate.adapters.contracts import (
    Arm,
    DepthCamera,
    DeviceFault,
    Devices,
    Operator,
    SimClock,
    Stethoscope,
)
from auscultate.logs import messages as m
from auscultate.logs.codec import Event
from auscultate.planning.policy import EndReason, RegionEnd, Selection
from auscultate.planning.types import CandidateSet, Region, landmarks_for

HOME: m.Pose7 = (0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 1.0)


class FakeArm(Arm):
    """The patient's surface is the plane z = 0 (normal +z); poses are (x, y, z, quaternion)."""

    def __init__(self, clock: SimClock, stiffness: float = 800.0) -> None:
        self.clock = clock
        self.pose = HOME
        self.contact = False
        self.force = 0.0
        self.commands: list[str] = []
        self.k = stiffness
        #: approaches (move_linear) refused as "collision" unless they start at home: the count of them
        self.crossing_refusals = 0

    def _move(self, pose: m.Pose7, v: float) -> m.MoveResult:
        d = float(np.linalg.norm(np.subtract(pose[:3], self.pose[:3])))
        dt = d / max(v, 1e-6)
        self.clock.advance(dt)
        self.pose = pose
        if pose[2] > 0.0:
            self.contact, self.force = False, 0.0
        return m.MoveResult(ok=True, pose=pose, duration_s=dt)

    def home(self, req: m.HomeRequest) -> m.MoveResult:
        self.commands.append("home")
        return self._move(HOME, req.v_max)

    def move_linear(self, req: m.MoveLinearRequest) -> m.MoveResult:
        self.commands.append("move_linear")
        if req.pose[2] < 0:
            raise DeviceFault("arm", "pose below the surface", kind="unreachable")
        if self.crossing_refusals > 0 and self.pose != HOME:
            self.crossing_refusals -= 1
            raise DeviceFault("arm", "the straight line to the target passes through the patient", kind="collision")
        return self._move(req.pose, req.v_max)

    def press(self, req: m.PressRequest) -> m.PressResult:
        self.commands.append("press")
        z0 = self.pose[2]
        depth = req.force_target / self.k
        travel = z0 + depth
        if travel > req.max_travel:
            return m.PressResult(
                contact=False, force_n=0.0, travel_m=req.max_travel, duration_s=req.max_travel / req.speed,
                pose=self.pose, trace_t=np.zeros(0), trace_force=np.zeros(0), trace_depth=np.zeros(0),
                reason="max_travel",
            )
        dt = travel / req.speed
        self.clock.advance(dt)
        t = np.linspace(0, dt, 20)
        f = np.clip((t * req.speed - z0) * self.k, 0, None)
        self.pose = (self.pose[0], self.pose[1], -depth, *self.pose[3:])  # type: ignore[assignment]
        self.contact, self.force = True, float(f[-1])
        return m.PressResult(
            contact=True, force_n=self.force, travel_m=travel, duration_s=dt, pose=self.pose,
            trace_t=t, trace_force=f, trace_depth=np.clip(t * req.speed - z0, 0, None),
        )

    def retract(self, req: m.RetractRequest) -> m.MoveResult:
        self.commands.append("retract")
        p = np.add(self.pose[:3], np.multiply(req.direction, req.distance))
        return self._move((float(p[0]), float(p[1]), float(p[2]), *self.pose[3:]), req.speed)  # type: ignore[arg-type]

    def stop(self, req: m.StopRequest) -> m.Stopped:
        self.commands.append("stop")
        return m.Stopped(pose=self.pose)

    def state(self) -> m.ArmState:
        return m.ArmState(joints=(0.0,) * 6, pose=self.pose, wrench=(0, 0, self.force, 0, 0, 0), in_contact=self.contact,
                          t_ns=self.clock.now_ns())


def quality_field(xy: np.ndarray) -> np.ndarray:
    """The fake patient's true quality: a bump 1 cm right of each grid landmark."""
    c = np.array([0.01, 0.0])
    d = np.linalg.norm((np.asarray(xy) % 0.1) - 0.05 - c, axis=-1)
    return np.exp(-d / 0.02)


class FakeCamera(DepthCamera):
    def __init__(self, clock: SimClock, n: int = 40) -> None:
        self.clock = clock
        g = np.linspace(-0.2, 0.2, n)
        xx, yy = np.meshgrid(g, g)
        self.points = np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)], axis=1).astype(np.float32)

    def scan(self, req: m.ScanRequest) -> m.PointCloud:
        self.clock.advance(1.0)
        normals = np.tile(np.array([0, 0, 1], np.float32), (len(self.points), 1))
        return m.PointCloud(side=req.side, points=self.points, normals=normals, camera_pose=(0, 0, 1, 0, 0, 0, 1), device_id="fake-cam")


class FakeStethoscope(Stethoscope):
    """Records a 60 Hz tone whose amplitude is the true quality under the chest piece (silence off the skin).

    ``silent_takes`` lists the recordings (1-based, counted over the exam) that come back silent even in
    contact, as when the diaphragm loses acoustic coupling.
    """

    def __init__(self, clock: SimClock, arm: FakeArm, rate: int = 2000) -> None:
        self.clock, self.arm, self.rate = clock, arm, rate
        self.silent_takes: set[int] = set()
        self.takes = 0

    def record(self, req: m.RecordRequest) -> m.Audio:
        self.takes += 1
        n = int(req.seconds * self.rate)
        t = np.arange(n) / self.rate
        coupled = self.arm.contact and self.takes not in self.silent_takes
        q = float(quality_field(np.array(self.arm.pose[:2]))) if coupled else 0.0
        x = (0.5 * q * np.sin(2 * np.pi * 60 * t)).astype(np.float32)
        self.clock.advance(req.seconds)
        return m.Audio(samples=x, sample_rate=self.rate, device_id="fake-steth", structure=req.structure)


@dataclass
class ScriptedOperator(Operator):
    """Says ``msg`` the first time the exam polls in ``state`` (``state()`` reads the exam's state)."""

    script: list[tuple[str, Any]] = field(default_factory=list)
    state: Callable[[], str] = lambda: ""
    shown: list[dict[str, object]] = field(default_factory=list)

    def poll(self) -> list[Any]:
        out = []
        for i, (st, msg) in enumerate(list(self.script)):
            if st == self.state():
                out.append(msg)
                self.script[i] = ("<done>", msg)
        return out

    def show(self, status: dict[str, object]) -> None:
        self.shown.append(status)


# ------------------------------------------------------------------------------------ components
@dataclass(frozen=True)
class FakeRegistration:
    landmarks: dict[str, np.ndarray]
    body_frame: np.ndarray
    fitness: float = 0.95
    residual_m: float = 0.003
    verdict: str = "good"
    reasons: tuple[str, ...] = ()
    reference: str = "fake-plane"


def fake_register(points: np.ndarray, normals: Any, side: str, seed: int = 0) -> FakeRegistration:
    names = landmarks_for("heart", "front") + landmarks_for("lung", "front") if side == "front" else landmarks_for("lung", "back")
    lm = {}
    for i, n in enumerate(names):
        lm[n] = np.array([-0.15 + 0.1 * (i % 4), -0.15 + 0.1 * (i // 4), 0.0]) + np.array([0.0, 0.0, 0.0])
    return FakeRegistration(landmarks=lm, body_frame=np.eye(4))


def fake_candidate_set(points: np.ndarray, normals: Any, body_frame: np.ndarray, side: str, voxel_m: float = 0.01) -> CandidateSet:
    n = normals if normals is not None else np.tile([0, 0, 1.0], (len(points), 1))
    return CandidateSet(points=points, normals=n, xy=points[:, :2].copy())


def fake_build_regions(cands: CandidateSet, landmarks: dict[str, np.ndarray], body_frame: np.ndarray,
                       names: Sequence[str], radius_m: float, structure: str, side: str) -> list[Region]:
    out = []
    for nme in names:
        c = landmarks[nme][:2]
        idx = np.flatnonzero(np.linalg.norm(cands.xy - c, axis=1) <= radius_m)
        out.append(Region(name=nme, landmark_xy=c, indices=idx, structure=structure, side=side))  # type: ignore[arg-type]
    return out


class FakePrior:
    def __init__(self, centers: np.ndarray) -> None:
        self.centers = centers

    def __call__(self, xy: np.ndarray, theta: Any = None) -> np.ndarray:
        d = np.min(np.linalg.norm(xy[:, None, :] - self.centers[None], axis=-1), axis=1)
        return np.exp(-d / 0.03)


def fake_prior(landmarks_xy: dict[str, np.ndarray], names: Sequence[str], decay_m: float = 0.03) -> FakePrior:
    return FakePrior(np.stack([landmarks_xy[n] for n in names]))


class GreedyPolicy:
    """Tries region points in order of prior value; ends a region at the threshold or budget."""

    name = "greedy"

    def __init__(self, cands: CandidateSet, regions: Sequence[Region], prior: Any, n_max: int = 2, threshold: float = 0.9, **_: Any) -> None:
        self.cands, self.regions, self.prior = cands, list(regions), prior
        self.n_max, self.threshold = n_max, threshold
        self.r = 0
        self.tried: list[int] = []
        self.obs: dict[int, float] = {}
        self.count = 0

    def next(self) -> Selection | None:
        if self.r >= len(self.regions):
            return None
        reg = self.regions[self.r]
        vals = self.prior(self.cands.xy[reg.indices])
        for j in np.argsort(-vals, kind="stable"):
            i = int(reg.indices[j])
            if i not in self.tried:
                return Selection(reg.name, i, "prior", float(vals[j]), (0.0, 0.0, 1.0))
        return None

    def _end(self, reason: EndReason) -> list[RegionEnd]:
        reg = self.regions[self.r]
        mine = {i: q for i, q in self.obs.items() if i in set(reg.indices.tolist())}
        best = max(mine, key=lambda i: mine[i]) if mine else None
        self.r += 1
        n = self.count
        self.count = 0
        return [RegionEnd(reg.name, reason, best, mine.get(best) if best is not None else None, n)]

    def observe(self, sel: Selection, quality: float) -> list[RegionEnd]:
        self.tried.append(sel.index)
        self.obs[sel.index] = quality
        self.count += 1
        if quality >= self.threshold:
            return self._end("adequate")
        if self.count >= self.n_max:
            return self._end("budget")
        return []

    def skip(self, sel: Selection, reason: str) -> list[RegionEnd]:
        self.tried.append(sel.index)
        self.count += 1
        return self._end("budget") if self.count >= self.n_max else []

    def posterior(self) -> tuple[np.ndarray, np.ndarray]:
        p = self.prior(self.cands.xy)
        return p, np.full_like(p, 0.1)

    @property
    def theta(self) -> tuple[float, float, float]:
        return (0.0, 0.0, 1.0)


def fake_make_policy(kind: str, cands: CandidateSet, regions: Sequence[Region], prior: Any, **kw: Any) -> GreedyPolicy:
    return GreedyPolicy(cands, regions, prior, n_max=min(int(kw.get("n_max", 2)), 2))


def fake_approach_pose(point: np.ndarray, normal: np.ndarray, d: float) -> tuple[float, ...]:
    p = np.asarray(point) + d * np.asarray(normal)
    return (float(p[0]), float(p[1]), float(p[2]), 1.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Score:
    quality: float
    flags: tuple[str, ...]
    features: dict[str, float]


class RmsEstimator:
    def score(self, audio: np.ndarray, sr: int) -> Score:
        a = np.asarray(audio, np.float64)
        if a.ndim != 1 or not np.isfinite(a).all():
            raise ValueError("audio must be finite mono")
        rms = float(np.sqrt(np.mean(a * a))) if a.size else 0.0
        if rms < 1e-6:
            return Score(0.0, ("silent",), {"rms": rms})
        if np.mean(np.abs(a) >= 0.999) > 0.01:
            return Score(0.0, ("clipped",), {"rms": rms})
        return Score(min(1.0, rms / 0.3536), (), {"rms": rms})


def fake_components() -> Any:
    from auscultate.planning.manual_landmarks import manual_registration
    from auscultate.statemachine.exam import Components

    return Components(
        register=fake_register,
        candidate_set=fake_candidate_set,
        build_regions=fake_build_regions,
        project_xy=lambda pts, bf: np.asarray(pts)[:, :2],
        prior_from_landmarks=fake_prior,
        make_policy=fake_make_policy,
        approach_pose=fake_approach_pose,
        estimators={"heart": RmsEstimator(), "lung": RmsEstimator()},
        manual_register=manual_registration,  # the real one: a pure function of the landmarks and the scan
    )


def fake_devices(clock: SimClock, operator: Operator | None = None) -> tuple[Devices, FakeArm]:
    arm = FakeArm(clock)
    return Devices(arm=arm, camera=FakeCamera(clock), stethoscope=FakeStethoscope(clock, arm), operator=operator or ScriptedOperator()), arm


def run_fake_exam(cfg: Any = None, seed: int = 3, session_id: str = "fake-exam", script: Any = ()) -> list[Event]:
    """The events of a whole exam run by the project's exam code on these fakes (real machine, real fold)."""
    from auscultate.statemachine.config import ExamConfig
    from auscultate.statemachine.exam import Exam

    clock = SimClock()
    op = ScriptedOperator(script=list(script))
    devices, _arm = fake_devices(clock, op)
    events: list[Event] = []
    exam = Exam(cfg or ExamConfig(), devices, clock, seed=seed, session_id=session_id,
                components=fake_components(), on_event=events.append)
    op.state = lambda: exam.machine.state
    exam.run()
    return events


def memoised_registration(comp: Any, memo: dict[tuple[Any, ...], Any] | None = None) -> Any:
    """``comp`` (the exam's components) with ``register`` answered from ``memo`` for a scan registered
    before (same points, normals, side, seed and options): the registration is a pure function of the
    scan, so tests that run many exams on one seeded patient register each scan once."""
    import hashlib

    real = comp.register
    memo = {} if memo is None else memo

    def digest(a: Any) -> str:
        return "none" if a is None else hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()

    def register(points: np.ndarray, normals: Any, side: str, seed: int = 0, **kw: Any) -> Any:
        key = (digest(points), digest(normals), side, seed, tuple(sorted(kw.items())))
        if key not in memo:
            memo[key] = real(points, normals, side, seed=seed, **kw)
        return memo[key]

    comp.register = register
    return comp
