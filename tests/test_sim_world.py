"""The simulated world: patient, quality field, press physics, sound clarity, determinism, operator."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
import trimesh
from scipy import stats

from auscultate.adapters.contracts import DeviceFault, SimClock
from auscultate.adapters.factory import DeviceConfigError, make_devices
from auscultate.adapters.sim import make_sim_devices
from auscultate.adapters.sim.operator import ScriptedOperator
from auscultate.adapters.sim.patient import Patient, PatientError
from auscultate.adapters.sim.world import SimWorld
from auscultate.logs.messages import (
    AbortRequest,
    ArmState,
    ConfirmPress,
    HomeRequest,
    MoveLinearRequest,
    PauseRequest,
    PressRequest,
    RecordRequest,
    RetractRequest,
    ReviewDecision,
    ScanRequest,
)
from auscultate.planning.body_model import landmark_xy
from auscultate.planning.motion import approach_pose
from auscultate.planning.types import HEART_LANDMARKS, LUNG_BACK_LANDMARKS, LUNG_FRONT_LANDMARKS

V, W = 0.065, 1.0


def world_point(
    world: SimWorld, body_xyz: np.ndarray, body_normal: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    t = world.world_from_body
    return t[:3, :3] @ body_xyz + t[:3, 3], t[:3, :3] @ body_normal


def surface_at(world: SimWorld, x: float, y: float) -> tuple[np.ndarray, np.ndarray]:
    """Base-frame point and outward normal of the facing side's surface above body coronal (x, y)."""
    body = world.patient.body
    assert body.profile is not None
    side = world.facing
    p = body.profile.surface_point(x, y, side)
    closest, _d, tri = body.mesh.nearest.on_surface(p[None])
    face = body.faces[int(tri[0])]
    bary = trimesh.triangles.points_to_barycentric(body.vertices[face][None], closest)[0]
    n = (body.vertex_normals[face] * bary[:, None]).sum(axis=0)  # smooth (interpolated) normal
    return world_point(world, closest[0], n / np.linalg.norm(n))


def press_at(devs, world: SimWorld, x: float, y: float, force: float = 7.0, limit: float = 15.0):  # type: ignore[no-untyped-def]
    p, n = surface_at(world, x, y)
    devs.arm.move_linear(MoveLinearRequest(pose=approach_pose(p, n, 0.08), v_max=V, w_max=W))
    pr = devs.arm.press(
        PressRequest(direction=tuple(-n), speed=0.03, force_target=force, force_limit=limit, max_travel=0.11)
    )
    return pr, n


# -------------------------------------------------------------------------------------- patient
def test_same_seed_same_patient_and_seeds_differ() -> None:
    a, b, c = Patient.generate(4), Patient.generate(4), Patient.generate(5)
    assert a.pseudonym == b.pseudonym and a.pseudonym.startswith("sim-")
    assert a.bmi == b.bmi and a.stiffness_n_per_m == b.stiffness_n_per_m
    assert all(np.array_equal(a.body.landmarks[k], b.body.landmarks[k]) for k in a.body.landmarks)
    assert np.array_equal(a.body.vertices, b.body.vertices)
    assert c.pseudonym != a.pseudonym and c.bmi != a.bmi


def test_bmi_range_and_bad_input() -> None:
    bmis = [Patient.generate(s).bmi for s in range(12)]
    assert all(17.0 <= b <= 36.0 for b in bmis) and max(bmis) - min(bmis) > 5.0
    assert Patient.generate(1, bmi=30.0).bmi == 30.0
    with pytest.raises(PatientError):
        Patient.generate(1, bmi=80.0)
    with pytest.raises(PatientError):
        Patient.generate(-3)


def test_true_landmarks_differ_from_the_clinical_rules() -> None:
    p = Patient.generate(7)
    assert p.body.profile is not None
    rules = landmark_xy(p.body.profile, p.body.shape)
    d = [
        np.linalg.norm(p.body.landmarks[k][:2] - np.array(rules[k][:2]))
        for k in HEART_LANDMARKS + LUNG_BACK_LANDMARKS
    ]
    assert all(0.003 <= x <= 0.025 for x in d), d


def test_quality_field_shape() -> None:
    p = Patient.generate(2, bmi=24.0)
    g = np.stack(np.meshgrid(np.linspace(-0.2, 0.2, 41), np.linspace(0.1, 0.55, 46)), axis=-1).reshape(-1, 2)
    for structure, side in (("heart", "front"), ("lung", "front"), ("lung", "back")):
        q = p.quality_xy(structure, side, g)  # type: ignore[arg-type]
        assert np.all((q >= 0.0) & (q <= 1.0))
    assert np.all(p.quality_xy("heart", "back", g) == 0.0)
    moved = 0
    for name in HEART_LANDMARKS + LUNG_FRONT_LANDMARKS:
        structure = "heart" if name.startswith("heart") else "lung"
        best_xy, best_q = p.best_point_xy(structure, "front", name)  # type: ignore[arg-type]
        at_lm = float(p.quality_xy(structure, "front", p.body.landmarks[name][None, :2])[0])  # type: ignore[arg-type]
        assert best_q >= at_lm - 1e-9 and best_q > 0.4
        if np.linalg.norm(best_xy - p.body.landmarks[name][:2]) > 0.003:
            moved += 1
        # far from every landmark the field is weak
        far = np.array([[0.0, 0.05]])  # low on the abdomen, > 15 cm from every landmark
        assert float(p.quality_xy(structure, "front", far)[0]) < 0.01  # type: ignore[arg-type]
    assert moved >= 4, "ribs should move the best point off the landmark in many regions"


def test_high_bmi_sounds_worse() -> None:
    lean, heavy = Patient.generate(9, bmi=19.0), Patient.generate(9, bmi=35.0)
    assert np.mean(list(heavy.amplitudes.values())) < 0.85 * np.mean(list(lean.amplitudes.values()))
    assert heavy.stiffness_n_per_m < lean.stiffness_n_per_m


# --------------------------------------------------------------------------------- determinism
def _run_script(seed: int) -> list[object]:
    clock = SimClock()
    devs, world = make_sim_devices(seed, clock, bmi=26.0)
    out: list[object] = [devs.camera.scan(ScanRequest(side="front"))]
    lm = world.patient.body.landmarks["heart-mitral"]
    pr, n = press_at(devs, world, float(lm[0]), float(lm[1]))
    out.append(pr)
    out.append(devs.stethoscope.record(RecordRequest(seconds=1.0, structure="heart")))
    out.append(devs.arm.retract(RetractRequest(direction=tuple(n), distance=0.1, speed=V)))
    out.append(clock.now_ns())
    return out


def test_same_seed_same_replies() -> None:
    a, b, c = _run_script(21), _run_script(21), _run_script(22)
    assert a == b
    assert a[0] != c[0] and a[2] != c[2]


# ------------------------------------------------------------------------------------- press
@pytest.mark.parametrize("bmi", [17.0, 22.0, 27.0, 32.0, 36.0])
def test_press_reaches_7n_and_never_exceeds_the_limit(bmi: float) -> None:
    clock = SimClock()
    devs, world = make_sim_devices(int(bmi) + 100, clock, bmi=bmi)
    for name in ("heart-mitral", "lung-front-lower-r", "heart-aortic"):
        lm = world.patient.body.landmarks[name]
        pr, n = press_at(devs, world, float(lm[0]), float(lm[1]), force=7.0, limit=9.0)
        assert pr.reason == "reached" and pr.contact
        assert abs(pr.force_n - 7.0) <= 0.5
        assert abs(world.force_n - 7.0) <= 0.5  # the true tissue force, not just the sensor
        assert float(np.max(pr.trace_force)) < 9.0
        assert len(pr.trace_t) <= 2000
        devs.arm.retract(RetractRequest(direction=tuple(n), distance=0.1, speed=V))


def test_press_is_simulated_at_control_rate_with_a_state_stream() -> None:
    clock = SimClock()
    devs, world = make_sim_devices(3, clock)
    got: list[ArmState] = []
    devs.arm.subscribe(got.append)
    lm = world.patient.body.landmarks["heart-tricuspid"]
    before = len(got)
    pr, _n = press_at(devs, world, float(lm[0]), float(lm[1]))
    stream = got[before + 1 :]  # after the move's own sample
    assert 40.0 * pr.duration_s <= len(stream) <= 60.0 * pr.duration_s + 2
    assert all(b.t_ns >= a.t_ns for a, b in zip(stream, stream[1:], strict=False))
    # the undecimated loop runs at 500 Hz: a 3 s press has > 1000 samples, kept whole below 2000
    assert len(pr.trace_t) >= 250 * pr.duration_s * 0.99
    depth = pr.trace_depth[-1]
    assert math.isclose(pr.force_n, world.patient.stiffness_n_per_m * depth, rel_tol=0.15)


def test_move_through_the_patient_is_a_collision() -> None:
    clock = SimClock()
    devs, world = make_sim_devices(3, clock)
    lm = world.patient.body.landmarks["heart-mitral"]
    p, n = surface_at(world, float(lm[0]), float(lm[1]))
    devs.arm.move_linear(MoveLinearRequest(pose=approach_pose(p, n, 0.08), v_max=V, w_max=W))
    t0 = clock.now_ns()
    with pytest.raises(DeviceFault) as ei:
        devs.arm.move_linear(MoveLinearRequest(pose=approach_pose(p - 0.04 * n, n, 0.0), v_max=V, w_max=W))
    assert ei.value.kind in ("collision", "unreachable")
    assert clock.now_ns() == t0


def test_press_out_of_reach_is_refused_before_moving_and_retract_always_works() -> None:
    """A press whose line leaves the arm's reach is refused up front (the arm, its joints and the clock
    unchanged); before, the press ended at a pose with stale joints and the retract then faulted."""
    clock = SimClock()
    devs, world = make_sim_devices(3, clock)
    lm = world.patient.body.landmarks["heart-mitral"]
    p, n = surface_at(world, float(lm[0]), float(lm[1]))
    devs.arm.move_linear(MoveLinearRequest(pose=approach_pose(p, n, 0.08), v_max=V, w_max=W))
    pose0, q0, t0 = world.tool_pose, world.joints.copy(), clock.now_ns()
    away = tuple(float(v) for v in p[:3] / np.linalg.norm(p[:3]))  # outwards from the base, 0.5 m more
    with pytest.raises(DeviceFault) as ei:
        devs.arm.press(PressRequest(direction=away, speed=0.03, force_target=7.0, force_limit=15.0, max_travel=0.5))
    assert ei.value.kind == "unreachable"
    assert world.tool_pose == pose0 and np.array_equal(world.joints, q0) and clock.now_ns() == t0
    # a reachable press ends with joints whose forward kinematics is the pressed pose, and retracts
    pr = devs.arm.press(
        PressRequest(direction=tuple(-n), speed=0.03, force_target=7.0, force_limit=15.0, max_travel=0.15)
    )
    assert pr.contact
    fk = world.kin.fk(world.joints)
    assert np.linalg.norm(fk[:3, 3] - np.asarray(pr.pose[:3])) < 2e-3
    devs.arm.retract(RetractRequest(direction=tuple(n), distance=pr.travel_m, speed=V))
    assert not world.in_contact


# ------------------------------------------------------------------------------------ sound
def _snr_db(x: np.ndarray, src: np.ndarray) -> float:
    """Simple SNR from the known clean source: r^2 is the target's share of the power."""
    r2 = float(np.corrcoef(x, src[: x.size])[0, 1] ** 2)
    r2 = min(max(r2, 1e-6), 1 - 1e-6)
    return 10.0 * math.log10(r2 / (1.0 - r2))


@pytest.fixture
def clean_folder(tmp_path: Path) -> tuple[Path, np.ndarray]:
    fs = 4000
    t = np.arange(6 * fs) / fs
    rng = np.random.default_rng(0)
    beat = np.zeros_like(t)
    for k in range(8):  # S1 / S2 pairs at 80 bpm
        for c, f in ((0.75 * k + 0.05, 50.0), (0.75 * k + 0.35, 80.0)):
            beat += np.exp(-0.5 * ((t - c) / 0.02) ** 2) * np.sin(2 * np.pi * f * t + rng.uniform(0, 6))
    src = beat - beat.mean()
    (tmp_path / "heart").mkdir()
    sf.write(tmp_path / "heart" / "clean.wav", (0.5 * src / np.max(np.abs(src))).astype(np.float32), fs)
    return tmp_path, src


def test_snr_follows_the_true_quality_field(clean_folder: tuple[Path, np.ndarray]) -> None:
    folder, src = clean_folder
    clock = SimClock()
    devs, world = make_sim_devices(8, clock, bmi=23.0, clean_sources=folder)
    devs.connect()
    lm = world.patient.body.landmarks["heart-mitral"]
    rng = np.random.default_rng(1)
    qs, snrs = [], []
    offsets = [(0.0, 0.0)] + [tuple(rng.uniform(-0.05, 0.05, size=2)) for _ in range(13)]
    for dx, dy in offsets:
        try:
            pr, n = press_at(devs, world, float(lm[0] + dx), float(lm[1] + dy))
        except DeviceFault as e:  # a straight-line approach can need a wrist flip: the exam skips such points
            assert e.kind in ("unreachable", "collision"), e
            devs.arm.home(HomeRequest(v_max=V, w_max=1.0))
            continue
        assert pr.contact
        qs.append(world.quality_at_contact("heart"))
        a = devs.stethoscope.record(RecordRequest(seconds=4.0, structure="heart"))
        snrs.append(_snr_db(a.samples.astype(np.float64), src / np.std(src)))
        devs.arm.retract(RetractRequest(direction=tuple(n), distance=0.1, speed=V))
    assert len(qs) >= 10, "too many unreachable points in the sweep"
    assert max(qs) - min(qs) > 0.3, "the sweep should span the field"
    assert len(qs) >= 8, f"only {len(qs)} of 12 points pressed"
    rho = stats.spearmanr(qs, snrs).statistic
    assert rho >= 0.8, (rho, qs, snrs)


def _envelope_snr_db(x: np.ndarray, fs: int) -> float:
    """Blind SNR of a heart recording: 95th over 50th percentile of the 30-150 Hz envelope (dB).

    S1/S2 make the envelope peaky; noise (rub, hum, breath, ambient) fills the floor between beats."""
    from scipy import signal

    sos = signal.butter(4, [30.0, 150.0], btype="bandpass", fs=fs, output="sos")
    env = np.abs(signal.hilbert(signal.sosfiltfilt(sos, x.astype(np.float64))))
    k = int(0.02 * fs)
    env = np.convolve(env, np.ones(k) / k, mode="same")
    return float(20.0 * np.log10(np.percentile(env, 95) / np.percentile(env, 50)))


def test_blind_snr_of_the_synthesizer_follows_the_true_quality_field() -> None:
    clock = SimClock()
    devs, world = make_sim_devices(9, clock, bmi=23.0)
    lm = world.patient.body.landmarks["heart-mitral"]
    rng = np.random.default_rng(1)
    qs, snrs = [], []
    for dx, dy in [(0.0, 0.0)] + [tuple(rng.uniform(-0.05, 0.05, size=2)) for _ in range(11)]:
        try:
            pr, n = press_at(devs, world, float(lm[0] + dx), float(lm[1] + dy))
        except DeviceFault as e:  # low on this chest the forearm would meet the table, or the wrist its singularity
            assert e.kind == "unreachable" and ("table" in str(e) or "singularity" in str(e))
            continue
        qs.append(world.quality_at_contact("heart"))
        a = devs.stethoscope.record(RecordRequest(seconds=4.0, structure="heart"))
        snrs.append(_envelope_snr_db(a.samples, a.sample_rate))
        devs.arm.retract(RetractRequest(direction=tuple(n), distance=0.1, speed=V))
    rho = stats.spearmanr(qs, snrs).statistic
    assert rho >= 0.8, (rho, qs, snrs)


def test_light_press_and_no_contact_sound_worse(clean_folder: tuple[Path, np.ndarray]) -> None:
    folder, src = clean_folder
    clock = SimClock()
    devs, world = make_sim_devices(8, clock, bmi=23.0, clean_sources=folder)
    lm = world.patient.body.landmarks["heart-pulmonic"]
    out = {}
    for f in (7.0, 2.5):
        pr, n = press_at(devs, world, float(lm[0]), float(lm[1]), force=f)
        assert abs(pr.force_n - f) < 0.5
        a = devs.stethoscope.record(RecordRequest(seconds=4.0, structure="heart"))
        out[f] = _snr_db(a.samples.astype(np.float64), src / np.std(src))
        devs.arm.retract(RetractRequest(direction=tuple(n), distance=0.1, speed=V))
    assert out[2.5] < out[7.0] - 3.0
    off = devs.stethoscope.record(RecordRequest(seconds=4.0, structure="heart"))
    assert float(np.sqrt(np.mean(off.samples.astype(np.float64) ** 2))) < 0.03
    assert _snr_db(off.samples.astype(np.float64), src / np.std(src)) < out[2.5]


def test_missing_clean_sources_fail_at_connect(tmp_path: Path) -> None:
    from auscultate.adapters.contracts import DeviceNotConnected

    devs, _world = make_sim_devices(1, SimClock(), clean_sources=tmp_path / "nope")
    with pytest.raises(DeviceNotConnected, match="does not exist"):
        devs.connect()


def test_simulated_time_does_not_sleep() -> None:
    clock = SimClock()
    devs, _world = make_sim_devices(1, clock)
    devs.stethoscope.record(RecordRequest(seconds=1.0, structure="lung"))  # warm the synthesizer
    t0 = time.perf_counter()
    devs.stethoscope.record(RecordRequest(seconds=10.0, structure="lung"))
    devs.arm.home(HomeRequest(v_max=V, w_max=W))
    assert time.perf_counter() - t0 < 2.0
    assert clock.now_ns() >= 11_000_000_000


def test_scan_turns_the_patient() -> None:
    clock = SimClock()
    devs, world = make_sim_devices(1, clock)
    front = devs.camera.scan(ScanRequest(side="front"))
    assert world.facing == "front"
    back = devs.camera.scan(ScanRequest(side="back"))
    assert world.facing == "back"
    # both clouds are in the base frame, in front of the robot at the chest's distance
    for pc in (front, back):
        x = np.median(pc.points[:, 0])
        assert 0.55 < x < 0.9
        assert np.median(pc.normals[:, 0]) < -0.5  # surfaces face the robot (and the camera behind it)


# ---------------------------------------------------------------------------------- operator
def test_scripted_operator_reviews_confirms_and_aborts() -> None:
    clock = SimClock()
    op = ScriptedOperator(clock=clock, review=["reject", "accept"], abort_at_state="Record")
    op.show({"state": "Scan", "phase": "front:heart"})
    assert op.poll() == []
    op.show({"state": "Review", "phase": "front:heart"})
    op.show({"state": "Review", "phase": "front:heart"})  # still the same review: one answer only
    got = op.poll()
    assert (
        len(got) == 1
        and isinstance(got[0], ReviewDecision)
        and got[0].decision == "reject"
        and got[0].side == "front"
    )
    op.show({"state": "Scan", "phase": "front:heart"})
    op.show({"state": "Review", "phase": "front:heart"})
    op.show({"state": "Approach", "phase": "front:heart"})
    got = op.poll()
    assert [type(g) for g in got] == [ReviewDecision, ConfirmPress] and got[0].decision == "accept"  # type: ignore[union-attr]
    op.show({"state": "Record", "phase": "front:heart"})
    got = op.poll()
    assert len(got) == 1 and isinstance(got[0], AbortRequest)


def test_scripted_operator_abort_and_pause_on_the_clock() -> None:
    clock = SimClock()
    op = ScriptedOperator(clock=clock, abort_at_time_s=5.0, pause_at_state="Plan", pause_for_s=2.0)
    op.show({"state": "Plan", "phase": "back:lung"})
    assert [type(g) for g in op.poll()] == [PauseRequest]
    clock.advance(1.0)
    assert op.poll() == []
    clock.advance(1.5)
    got = op.poll()
    assert len(got) == 1 and isinstance(got[0], PauseRequest) and not got[0].paused
    clock.advance(3.0)
    got = op.poll()
    assert len(got) == 1 and isinstance(got[0], AbortRequest)
    assert op.poll() == []


# ----------------------------------------------------------------------------------- factory
def test_factory_kinds() -> None:
    devs, world = make_devices("sim", seed=2, clock=SimClock(), bmi=20.0)
    assert world is not None and world.patient.bmi == 20.0
    assert devs.arm.device_id == "sim-ur5e"
    with pytest.raises(DeviceConfigError):
        make_devices("zenoh", seed=0, clock=SimClock())
    with pytest.raises(DeviceConfigError):
        make_devices("hardware", seed=0, clock=SimClock())  # type: ignore[arg-type]


@pytest.mark.parametrize("world_name", ["default", "mujoco"])
def test_lines_into_the_table_or_the_wrist_singularity_are_refused(world_name: str) -> None:
    """The planner's line check (both worlds): a line whose waypoints take a link within 5 mm of the
    table, or wrist 2 within 0.1 rad of its singularity, is "unreachable"; a line that starts worse off
    and gets better (a retract out of such a pose) is not refused."""
    if world_name == "mujoco":
        pytest.importorskip("mujoco")
    from tests.test_kinematics import Q_CLEAR, Q_WRIST_IN_TABLE

    devs, _ = make_sim_devices(0, SimClock(), world=world_name)
    arm = devs.arm
    bad, good = [np.array(Q_WRIST_IN_TABLE)], [np.array(Q_CLEAR)]
    target = (0.6, -0.2, 0.1)
    with pytest.raises(DeviceFault) as e:
        arm._check_line(bad, target, np.array(Q_CLEAR))  # type: ignore[attr-defined]
    assert e.value.kind == "unreachable" and "wrist 1" in str(e.value) and "table" in str(e.value)
    arm._check_line(good, target, np.array(Q_WRIST_IN_TABLE))  # type: ignore[attr-defined]  # out of it
    arm._check_line(bad, target, np.array(Q_WRIST_IN_TABLE))  # type: ignore[attr-defined]  # no worse
    near = np.array(Q_CLEAR)
    near[4] = 0.03
    with pytest.raises(DeviceFault, match="singularity"):
        arm._check_line([near], target, np.array(Q_CLEAR))  # type: ignore[attr-defined]
    arm._check_line([np.array(Q_CLEAR)], target, near)  # type: ignore[attr-defined]


# the arm after a retract low on the right side of seed 0's torso (BMI 26, the MuJoCo cell): going
# home from there in joint space swung the arm through the chest
Q_LOW_RIGHT_SIDE = (3.566, -0.29, 1.195, -2.969, 2.839, -0.513)


@pytest.mark.parametrize("world_name", ["default", "mujoco"])
def test_home_backs_off_in_front_of_the_patient_when_its_sweep_would_cross_it(world_name: str) -> None:
    if world_name == "mujoco":
        pytest.importorskip("mujoco")
    from auscultate.adapters.sim.arm import HOME_CLEARANCE_M
    from auscultate.logs.messages import HomeRequest
    from auscultate.planning.kinematics import HOME_JOINTS

    clock = SimClock()
    devs, world = make_sim_devices(0, clock, bmi=26.0, world=world_name)
    arm = devs.arm
    q0 = np.array(Q_LOW_RIGHT_SIDE)
    if world_name == "mujoco":
        world.data.qpos[:] = q0  # type: ignore[attr-defined]
        world.data.qvel[:] = 0.0  # type: ignore[attr-defined]
        arm._sync_world()  # type: ignore[attr-defined]
    else:
        world.set_tool(world.kin.fk(q0), q0)
    assert arm._sweep_gap(world.joints, np.array(HOME_JOINTS)) < 0.0  # type: ignore[attr-defined]  # straight home: through the chest
    forces: list[float] = []
    arm.subscribe(lambda st: forces.append(float(np.linalg.norm(st.wrench[:3]))))
    req = HomeRequest(v_max=V, w_max=W)
    back, q_back, _, line_t, joint_t = arm._home_plan(world, req)  # type: ignore[attr-defined]
    assert back is not None and back[0] < world.patient_front_x() - 0.1
    assert arm._sweep_gap(q_back, np.array(HOME_JOINTS)) >= HOME_CLEARANCE_M  # type: ignore[attr-defined]
    t0 = clock.now_ns()
    r = arm.home(req)
    assert r.ok and np.allclose(world.joints, HOME_JOINTS, atol=0.02)
    assert r.duration_s == pytest.approx(line_t + joint_t) and clock.now_ns() - t0 == pytest.approx(r.duration_s * 1e9, rel=1e-6)
    assert max(forces, default=0.0) < 1.0 and not world.in_contact  # nothing touched on the way


def test_a_move_that_brings_the_chest_piece_to_the_skin_is_refused() -> None:
    """Moves (not presses, not retracts) keep the chest piece 1 cm off the skin: the same approach line is
    refused as "collision" when it ends 5 mm off the skin, allowed when it ends 3 cm off, and a move that
    starts closer than that (leaving the skin) is allowed."""
    clock = SimClock()
    devs, world = make_sim_devices(3, clock)
    arm = devs.arm
    lm = world.patient.body.landmarks["heart-mitral"]
    p, n = surface_at(world, float(lm[0]), float(lm[1]))
    devs.arm.move_linear(MoveLinearRequest(pose=approach_pose(p, n, 0.08), v_max=V, w_max=W))
    with pytest.raises(DeviceFault, match="chest piece") as e:
        devs.arm.move_linear(MoveLinearRequest(pose=approach_pose(p, n, 0.005), v_max=V, w_max=W))
    assert e.value.kind == "collision"
    devs.arm.move_linear(MoveLinearRequest(pose=approach_pose(p, n, 0.03), v_max=V, w_max=W))
    arm._check_chest_piece(approach_pose(p, n, 0.004), approach_pose(p, n, 0.006))  # type: ignore[attr-defined]
