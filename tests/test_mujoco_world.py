"""The MuJoCo cell (docs/mujoco.md): its model, its tissue law, a property test of presses, a full
exam that reaches Done and replays identically, and the arm's faults of docs/faults.md on it.

``AUSCULTATE_PRESS_EXAMPLES`` sets how many random presses the property test makes (the suite: 12;
the issue's 200 with ``AUSCULTATE_PRESS_EXAMPLES=200 ... -o timeout=2400``, 16 minutes on the loaded
2-core machine).
The suite runs four of the arm's faults on the MuJoCo cell and two of the faults during the abort
(:data:`ABORT_SUITE`; a short exam of 2-10 s each); ``AUSCULTATE_MUJOCO_FAULTS=all`` runs every one of
:data:`ARM_FAULTS` and all fifteen cases of ``tests/test_fault_matrix.py``'s ``ABORT_OUTCOME`` (about
70 s at load 2).
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("mujoco")

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from auscultate.adapters.contracts import SimClock  # noqa: E402
from auscultate.adapters.factory import make_devices  # noqa: E402
from auscultate.adapters.sim import make_sim_devices  # noqa: E402
from auscultate.adapters.sim.mujoco_arm import chain_fk_jac  # noqa: E402
from auscultate.adapters.sim.mujoco_world import MujocoWorld  # noqa: E402
from auscultate.logs import messages as m  # noqa: E402
from auscultate.logs.mcap_log import read_log  # noqa: E402
from auscultate.planning.kinematics import HOME_JOINTS  # noqa: E402
from auscultate.planning.motion import approach_pose  # noqa: E402
from auscultate.replay.replayer import format_report, replay_log  # noqa: E402
from auscultate.statemachine.config import load_config  # noqa: E402
from auscultate.statemachine.exam import EXIT_ABORTED, EXIT_DONE  # noqa: E402
from auscultate.statemachine.runner import RunOptions, run_with_devices, session_id_for  # noqa: E402
from tests.contract_suite import surface_target  # noqa: E402
from tests.test_abort_faults import _abort_part  # noqa: E402
from tests.test_fault_matrix import ABORT_OUTCOME  # noqa: E402

F_LIMIT = 15.0
MAX_TRAVEL = 0.05
PAST_SURFACE = 0.03
PRESS_EXAMPLES = int(os.environ.get("AUSCULTATE_PRESS_EXAMPLES", "12"))


@pytest.fixture(scope="module")
def cell() -> Any:
    clock = SimClock()
    devices, world = make_sim_devices(11, clock, bmi=27.0, world="mujoco")
    assert isinstance(world, MujocoWorld)
    devices.arm.configure_safety(PAST_SURFACE)  # type: ignore[attr-defined]
    devices.arm.home(m.HomeRequest(v_max=0.065, w_max=1.0))
    p, n = surface_target(devices.camera.scan(m.ScanRequest(side="front")))
    return devices, world, p, n


def test_model_kinematics_are_the_planners(cell: Any) -> None:
    import mujoco

    _, w, _, _ = cell
    d = mujoco.MjData(w.model)
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.uniform(-2.5, 2.5, 6)
        d.qpos[:] = q
        mujoco.mj_kinematics(w.model, d)
        t = w.kin.fk(q)
        assert np.allclose(d.site_xpos[w.site_tip], t[:3, 3], atol=1e-9)
        assert np.allclose(d.site_xmat[w.site_tip].reshape(3, 3), t[:3, :3], atol=1e-9)
        # the moves' batched chain (their reference) is MuJoCo's: position, rotation, Jacobian
        jp, jr = np.zeros((3, 6)), np.zeros((3, 6))
        mujoco.mj_comPos(w.model, d)
        mujoco.mj_jacSite(w.model, d, jp, jr, w.site_tip)
        bp, br, bjp, bjr = chain_fk_jac(q[None], w.kin.tool_length_m)
        assert np.allclose(bp[0], d.site_xpos[w.site_tip], atol=1e-12)
        assert np.allclose(br[0], d.site_xmat[w.site_tip].reshape(3, 3), atol=1e-12)
        assert np.allclose(bjp[0], jp, atol=1e-12) and np.allclose(bjr[0], jr, atol=1e-12)
    masses = [w.model.body(f"link{i}").mass[0] for i in range(1, 7)]
    assert np.allclose(masses, (3.761, 8.058, 2.846, 1.37, 1.3, 0.365))
    assert np.allclose(w.model.actuator_ctrlrange[:, 1], (150, 150, 150, 28, 28, 28))


def test_height_field_is_the_patient_surface(cell: Any) -> None:
    """mj_ray on the height field and Open3D on the patient mesh agree within 1 mm over the chest."""
    _, w, p, n = cell
    rng = np.random.default_rng(1)
    gaps = []
    for _ in range(100):
        o = p + 0.1 * n + np.array([0.0, *rng.uniform(-0.08, 0.08, 2)])
        hit = w.raycast(o, -n, 0.3)
        t = w.mj_raycast(o[None], (-n)[None], 0.3)[0]
        if hit is not None and math.isfinite(t):
            gaps.append(abs(t - hit.t))
    assert len(gaps) > 80 and max(gaps) < 1e-3, max(gaps)


def _recording(cast: Any, out: dict[str, Any]) -> Any:
    def f(eye: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t, nrm = cast(eye, dirs)
        out.update(eye=eye, dirs=dirs, t=np.asarray(t, np.float64), n=np.asarray(nrm, np.float64))
        return t, nrm
    return f


@pytest.mark.parametrize("side", ["front", "back"])
def test_camera_rays_on_the_height_field_are_the_mesh_ones(side: str) -> None:
    """The MuJoCo camera's rays (mj_multiRay into the height field) and the default camera's (Open3D on the
    mesh), the same rays of the same seeded camera: over the chest both hit, their depths agree (median
    0.2 mm, 99 % within 1 mm, all within 2.5 mm: the field is the mesh sampled at 1 cm) and so do the
    normals (median within 3 deg); over the whole view the field adds no return the mesh has not."""
    from auscultate.planning.scan_sim import mesh_caster, simulate_scan

    w = MujocoWorld.generate(5, SimClock(), bmi=30.0)
    w.present(side)  # type: ignore[arg-type]
    body = w.patient.body
    got: dict[str, dict[str, Any]] = {"mj": {}, "o3d": {}}
    for name, cast in (("mj", w.scan_caster()), ("o3d", mesh_caster(body))):
        simulate_scan(body, side, np.random.default_rng(7), world_from_body=w.world_from_body,  # type: ignore[arg-type]
                      cast=_recording(cast, got[name]))
    mj, o3 = got["mj"], got["o3d"]
    assert np.array_equal(mj["dirs"], o3["dirs"])
    hit_mj, hit_o3 = np.isfinite(mj["t"]), np.isfinite(o3["t"])
    assert not np.any(hit_mj & ~hit_o3)
    assert hit_mj.sum() > 0.95 * hit_o3.sum()
    d = o3["dirs"].astype(np.float64)
    p = o3["eye"] + np.where(hit_o3, o3["t"], 0.0)[:, None] * d  # body frame
    lo, hi = body.vertices.min(axis=0), body.vertices.max(axis=0)
    chest = hit_o3 & (np.abs(p[:, 0] - 0.5 * (lo[0] + hi[0])) < 0.12) & (p[:, 1] > lo[1] + 0.45 * (hi[1] - lo[1])) & (
        p[:, 1] < lo[1] + 0.8 * (hi[1] - lo[1]))
    assert chest.sum() > 1500 and np.all(hit_mj[chest])
    gap = np.abs(mj["t"][chest] - o3["t"][chest]) * np.linalg.norm(d[chest], axis=1)
    assert np.median(gap) < 2e-4 and np.quantile(gap, 0.99) < 1e-3 and gap.max() < 2.5e-3, (
        np.median(gap), np.quantile(gap, 0.99), gap.max())
    na, nb = mj["n"][chest], o3["n"][chest]
    cos = np.abs(np.einsum("ij,ij->i", na, nb)) / np.linalg.norm(na, axis=1) / np.linalg.norm(nb, axis=1)
    assert np.median(np.degrees(np.arccos(np.clip(cos, 0.0, 1.0)))) < 3.0


def test_mujoco_camera_is_the_default_camera() -> None:
    """Same seed, same side: the MuJoCo world's camera has the default world's pose (the same random
    draws), about as many returns, unit normals facing it, all on the patient (not the arm at home, which
    is between the camera and the patient)."""
    from auscultate.adapters.sim.camera import SimCamera
    from auscultate.adapters.sim.world import SimWorld

    for side in ("front", "back"):
        # fresh worlds for each side: the noise draws as many numbers as there are hits, so the camera's
        # stream differs between the worlds after a first scan
        mw, dw = MujocoWorld.generate(2, SimClock()), SimWorld.generate(2, SimClock())
        a = SimCamera(mw).scan(m.ScanRequest(side=side))
        b = SimCamera(dw).scan(m.ScanRequest(side=side))
        assert a.camera_pose == b.camera_pose
        assert 0.95 * len(b.points) < len(a.points) <= len(b.points)
        pts, nrm = a.points.astype(np.float64), a.normals.astype(np.float64)
        assert np.allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-5)
        eye = np.array(a.camera_pose[:3])
        assert np.mean(np.einsum("ij,ij->i", nrm, eye - pts) > 0) > 0.99
        # the returns lie on the patient's skin (the mesh, along the normal), within the noise but at the
        # torso's cut ends, where a ray along the normal can pass the mesh's edge
        hits = [mw.raycast(p + 0.05 * n, -n, 0.1) for p, n in zip(pts[::20], nrm[::20], strict=True)]
        assert np.mean([h is not None and abs(h.t - 0.05) < 0.005 for h in hits]) > 0.99


def test_registration_on_a_mujoco_scan_is_the_default_cameras(components: Any) -> None:
    """The exam's registration on the MuJoCo camera's front scan: landmark error within 2 mm of the one on
    the default camera's scan of the same patient (MAE over the landmarks). (The exams below scan this
    patient first too: the memoised registration answers them.)"""
    from auscultate.adapters.sim.camera import SimCamera
    from auscultate.adapters.sim.world import SimWorld

    maes = []
    for w in (MujocoWorld.generate(3, SimClock()), SimWorld.generate(3, SimClock())):
        pc = SimCamera(w).scan(m.ScanRequest(side="front"))
        res = components.register(np.asarray(pc.points, np.float64), np.asarray(pc.normals, np.float64), "front",
                                  seed=3)
        t = w.patient.world_from_body["front"]
        errs = [np.linalg.norm(np.asarray(v) - (t[:3, :3] @ w.patient.body.landmarks[k] + t[:3, 3]))
                for k, v in res.landmarks.items()]
        assert res.verdict == "good", res.reasons
        maes.append(float(np.mean(errs)))
    assert abs(maes[0] - maes[1]) <= 2e-3, maes


NO_GL_CHILD = """
import json, pickle, sys, hashlib
import numpy as np, mujoco
from auscultate.adapters.sim.mujoco_world import height_field_caster
from auscultate.planning.scan_sim import simulate_scan
model, surface, body, pose, geom, rng, side = pickle.load(open(sys.argv[1], "rb"))
data = mujoco.MjData(model)
mujoco.mj_forward(model, data)
pts, nrm, cam = simulate_scan(body, side, rng, world_from_body=pose,
                              cast=height_field_caster(model, data, side, surface, geom, pose))
maps = open("/proc/self/maps").read()
libs = sorted({l.rsplit("/", 1)[-1] for l in maps.split() if ".so" in l})
print(json.dumps({"sha": hashlib.sha256(pts.astype(np.float32).tobytes()).hexdigest(),
                  "gl_libs": [x for x in libs if x.startswith(("libGL", "libEGL", "libOSMesa", "libOpenGL"))],
                  "modules": [k for k in sys.modules if k.split(".")[0] in ("open3d", "OpenGL")]}))
"""


def test_mujoco_camera_needs_no_opengl(tmp_path: Path) -> None:
    """The MuJoCo camera's path (the shared rays and noise, mj_multiRay) run in a fresh process on the
    cell's compiled model: the same scan as the camera's, with no OpenGL library loaded and neither Open3D
    nor PyOpenGL imported."""
    import copy
    import hashlib
    import json
    import pickle
    import subprocess
    import sys

    from auscultate.adapters.sim.camera import SimCamera

    w = MujocoWorld.generate(4, SimClock())
    w.present("back")
    state = (w.model, w.surfaces["back"], w.patient.body, w.world_from_body, w.geom_skin["back"],
             copy.deepcopy(w.rngs["camera"]), "back")
    (tmp_path / "cell.pkl").write_bytes(pickle.dumps(state))
    pc = SimCamera(w).scan(m.ScanRequest(side="back"))
    out = subprocess.run([sys.executable, "-c", NO_GL_CHILD, str(tmp_path / "cell.pkl")], capture_output=True,
                         text=True, timeout=120, check=True, cwd=Path(__file__).resolve().parents[1])
    child = json.loads(out.stdout.strip().splitlines()[-1])
    assert child["sha"] == hashlib.sha256(pc.points.tobytes()).hexdigest()
    assert child["gl_libs"] == [] and child["modules"] == [], child


def _press(devices: Any, world: MujocoWorld, p: np.ndarray, n: np.ndarray, k: float, mu: float,
           tilt: float, az: float) -> tuple[m.PressResult, float, bool]:
    world.set_tissue(k)
    world.set_friction(mu)
    arm = devices.arm
    arm.move_linear(m.MoveLinearRequest(pose=approach_pose(p, n, 0.03), v_max=0.065, w_max=1.0))
    # a press direction up to `tilt` off the inward normal
    a = np.cross(n, [0.0, 0.0, 1.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    d = -(math.cos(tilt) * n + math.sin(tilt) * (math.cos(az) * a + math.sin(az) * b))
    pr = arm.press(m.PressRequest(direction=tuple(d), speed=0.03, force_target=7.0, force_limit=F_LIMIT,
                                  max_travel=MAX_TRAVEL))
    peak = max(arm.telemetry.force) if arm.telemetry.force else 0.0
    arm.retract(m.RetractRequest(direction=tuple(n), distance=max(pr.travel_m, 0.0) + 0.01, speed=0.065))
    return pr, peak, world.in_contact or world.tissue_contact() >= 0


@settings(max_examples=PRESS_EXAMPLES, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(
    k=st.floats(700.0, 2100.0),  # the patient model's stiffness range (1700 - 45 (BMI - 17), x exp(N(0, 0.1)))
    mu=st.floats(0.05, 1.2),
    tilt=st.floats(0.0, math.radians(30.0)),
    az=st.floats(0.0, 2 * math.pi),
)
def test_random_presses_stay_safe(cell: Any, k: float, mu: float, tilt: float, az: float) -> None:
    devices, world, p, n = cell
    pr, peak, still_touching = _press(devices, world, p, n, k, mu, tilt, az)
    assert float(np.max(pr.trace_force)) <= F_LIMIT and peak <= F_LIMIT, (pr.reason, peak)
    assert pr.travel_m <= MAX_TRAVEL + 1e-3, pr.travel_m
    assert not still_touching, "the press did not end retracted"
    if pr.reason == "reached":
        assert abs(pr.force_n - 7.0) <= 0.5


def test_tissue_force_is_the_patients_law(cell: Any) -> None:
    """A settled press: MuJoCo's contact force is k_t * indentation within 5 %, and the sensor agrees."""
    devices, world, p, n = cell
    world.set_tissue(1200.0, 15.0)
    world.set_friction(0.5)
    devices.arm.move_linear(m.MoveLinearRequest(pose=approach_pose(p, n, 0.03), v_max=0.065, w_max=1.0))
    pr = devices.arm.press(m.PressRequest(direction=tuple(-n), speed=0.03, force_target=7.0, force_limit=15.0,
                                          max_travel=MAX_TRAVEL))
    assert pr.reason == "reached"
    f, normal, r = world.tissue_force()
    assert abs(f - 1200.0 * r) <= 0.05 * f, (f, r)
    assert np.allclose(world.sensor_force(), f * normal, atol=0.05 * f)
    devices.arm.retract(m.RetractRequest(direction=tuple(n), distance=pr.travel_m + 0.01, speed=0.065))


def test_recording_runs_the_physics_and_the_sound_follows_it(cell: Any) -> None:
    """A recording after a press steps MuJoCo for its length under the press's controller: the arm's
    stream carries the sensor at 50 Hz, the force MuJoCo reports over the recording is held at the
    target, and a recording after a move (not pressed) steps nothing."""
    devices, world, p, n = cell
    world.set_tissue(1200.0, 15.0)
    world.set_friction(0.5)
    arm = devices.arm
    arm.move_linear(m.MoveLinearRequest(pose=approach_pose(p, n, 0.03), v_max=0.065, w_max=1.0))
    pr = arm.press(m.PressRequest(direction=tuple(-n), speed=0.03, force_target=7.0, force_limit=15.0,
                                  max_travel=MAX_TRAVEL))
    assert pr.reason == "reached"
    states: list[m.ArmState] = []
    arm.subscribe(states.append)
    steps, t0 = world.physics_steps, world.clock.now_ns()
    audio = devices.stethoscope.record(m.RecordRequest(seconds=2.0, structure="heart"))
    assert world.physics_steps - steps == 1000  # 2 s at 500 Hz
    assert world.clock.now_ns() - t0 == 2_000_000_000
    assert len(audio.samples) == 2 * devices.stethoscope.sample_rate  # type: ignore[attr-defined]
    held = [s for s in states if t0 < s.t_ns <= t0 + 2_000_000_000]
    assert len(held) == 100 and all(s.in_contact for s in held)
    f = np.array([np.linalg.norm(s.wrench[:3]) for s in held])
    assert abs(float(f.mean()) - 7.0) < 0.3 and float(f.std()) > 0.0, f  # the controller at work, not a copy
    trace = world.hold(0.5)  # what the stethoscope hears: MuJoCo's contact force
    assert trace is not None and len(trace) == 25 and np.all(np.abs(trace - 7.0) < 0.6), trace
    arm.retract(m.RetractRequest(direction=tuple(n), distance=pr.travel_m + 0.01, speed=0.065))
    steps = world.physics_steps
    assert world.hold(0.5) is None and world.physics_steps == steps  # off the skin: nothing to simulate


# ------------------------------------------------------------------------------------ exams
OVERRIDES = ["phases=front:heart", "recording.seconds=2", "recording.sample_rate=2000", "bo.n_max=1"]


@pytest.fixture(scope="module")
def components() -> Any:
    """The exam's components, the registration (a pure function of the scan) computed once per scan."""
    from auscultate.statemachine import exam as exam_module
    from tests.fakes import memoised_registration

    return memoised_registration(exam_module.default_components())


def _exam(out: Path, faults: tuple[str, ...] = (), seed: int = 3, components: Any = None,
          world_name: str = "mujoco") -> Any:
    cfg = load_config(None, OVERRIDES)
    clock = SimClock()
    devices, world = make_devices("sim", seed=seed, clock=clock, sample_rate=cfg.recording.sample_rate,
                                  world=world_name)
    assert world is not None
    opts = RunOptions(seed=seed, out=out, rerun="none", faults=faults, world=world_name, components=components)
    out.mkdir(parents=True)
    res = run_with_devices(cfg, opts, devices, clock, out, session_id_for(seed, cfg), world.patient.pseudonym,
                           world=world)
    return res, world


def test_exam_on_mujoco_reaches_done_and_replays_identically(tmp_path: Path) -> None:
    res, world = _exam(tmp_path / "run")
    assert res.result.exit_code == EXIT_DONE, res.result.reason
    assert res.summary["auscultations"] >= 2
    assert not world.in_contact
    rep = replay_log(res.log_path)
    assert rep.identical, format_report(rep)
    assert rep.compared > 20


#: the arm's faults of docs/faults.md (the rest concern the camera, stethoscope and operator) and their
#: documented outcomes, as tests/test_fault_matrix.py has them
ARM_FAULTS = [
    ("arm.timeout@Press", EXIT_ABORTED),
    ("arm.timeout@Approach", EXIT_ABORTED),
    ("arm.unreachable@Approach", EXIT_DONE),
    ("arm.unreachable@Press", EXIT_DONE),
    ("arm.force_spike@Press", EXIT_ABORTED),
    ("arm.no_contact@Press", EXIT_DONE),
    ("arm.wrench_dropout@Press", EXIT_ABORTED),
    ("arm.wrench_dropout@Record", EXIT_ABORTED),
    ("arm.retract_timeout@Retract", EXIT_ABORTED),
    ("device.lost@Press", EXIT_ABORTED),
    ("payload.malformed@Retract", EXIT_ABORTED),
]


SUITE_FAULTS = ("arm.timeout@Press", "arm.unreachable@Approach", "arm.force_spike@Press", "arm.no_contact@Press")
FAULT_CASES = [c for c in ARM_FAULTS if os.environ.get("AUSCULTATE_MUJOCO_FAULTS") == "all" or c[0] in SUITE_FAULTS]


@pytest.mark.parametrize("spec,code", FAULT_CASES, ids=[s for s, _ in FAULT_CASES])
def test_arm_fault_on_mujoco(tmp_path: Path, spec: str, code: int, components: Any) -> None:
    res, world = _exam(tmp_path / "run", faults=(spec,), components=components)
    assert res.result.exit_code == code, res.result.reason
    assert not world.in_contact and world.tissue_contact() < 0, "the stethoscope must end off the patient"
    if code == EXIT_ABORTED:
        assert res.result.alarm == ""


#: the faults during the abort (docs/faults.md, second table) with their documented outcome
#: ``(stethoscope_off, homed)``, from Record (stethoscope pressed on the patient) and from Plan (off it)
ABORT_SUITE = (("arm.retract_timeout@Abort:2", "Record"), ("arm.timeout@Abort", "Record"))
ABORT_CASES = [c for c in sorted(ABORT_OUTCOME) if os.environ.get("AUSCULTATE_MUJOCO_FAULTS") == "all" or c in ABORT_SUITE]


def _abort_calls(events: list[Any]) -> list[str]:
    """What the abort asked of the arm and what failed, in order (from the log read back)."""
    _, during = _abort_part(events)
    out = []
    for p in during:
        if isinstance(p, (m.StopRequest, m.RetractRequest, m.HomeRequest)):
            out.append(type(p).__name__)
        elif isinstance(p, m.DeviceFault):
            out.append(f"fault:{p.request}:{p.kind}")
        elif isinstance(p, m.ExamAborted):
            out.append(f"aborted:{p.stethoscope_off}:{p.homed}:{bool(p.alarm)}")
    return out


@pytest.mark.parametrize("spec,start", ABORT_CASES, ids=[f"{s}-from-{w}" for s, w in ABORT_CASES])
def test_fault_during_the_abort_on_mujoco(tmp_path: Path, spec: str, start: str, components: Any) -> None:
    """A second fault hits the abort on the MuJoCo cell: the documented outcome, the MuJoCo contact where
    the record says the stethoscope is, the same sequence of arm calls and faults as the default world,
    and an identical replay."""
    off, homed = ABORT_OUTCOME[(spec, start)]
    faults = (f"operator.abort@{start}", spec)
    res, world = _exam(tmp_path / "mujoco", faults=faults, components=components)
    assert res.result.exit_code == EXIT_ABORTED, res.result.reason
    events = read_log(res.log_path)
    rec = events[-1].payload
    assert isinstance(rec, m.ExamAborted) and (rec.stethoscope_off, rec.homed) == (off, homed), rec
    limit = load_config(None, OVERRIDES).safety.force_limit_n
    if off:
        assert not world.in_contact and world.tissue_contact() < 0 and rec.alarm == ""
        if homed:
            np.testing.assert_allclose(world.joints, HOME_JOINTS, atol=2e-3)
    else:
        # held where it pressed: MuJoCo still reports the chest piece in the skin, under the force limit
        assert world.in_contact and world.tissue_contact() >= 0 and 0.0 < world.tissue_force()[0] <= limit
        assert rec.alarm.startswith("ALARM: the stethoscope may still be on the patient")
    ref, _ = _exam(tmp_path / "default", faults=faults, components=components, world_name="default")
    assert _abort_calls(events) == _abort_calls(read_log(ref.log_path))
    rep = replay_log(res.log_path, components=components)
    assert rep.identical, format_report(rep)


def test_unknown_world_is_a_config_error() -> None:
    from auscultate.adapters.factory import DeviceConfigError

    with pytest.raises(DeviceConfigError, match="world"):
        make_devices("sim", seed=0, clock=SimClock(), world="bullet")
