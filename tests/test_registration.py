"""Visual registration: rigid recovery, deformed bodies, the verdict, bad input, the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from auscultate.planning.body_model import BodyShape, body_from_arrays, make_body
from auscultate.planning.manual_landmarks import manual_registration
from auscultate.planning.paper_pipeline import register_paper_pipeline
from auscultate.planning.point_cloud import read_point_cloud
from auscultate.planning.reg_common import RegistrationInputError
from auscultate.planning.registration import register
from auscultate.planning.scan_sim import random_rigid, simulate_scan
from auscultate.planning.types import BACK_LANDMARKS, FRONT_LANDMARKS


def _err(res_lm: dict, body_lm: dict, world: np.ndarray) -> dict[str, float]:
    return {
        k: float(np.linalg.norm(v - (world[:3, :3] @ body_lm[k] + world[:3, 3]))) for k, v in res_lm.items()
    }


@pytest.fixture(scope="module")
def rigid_case():
    rng = np.random.default_rng(11)
    body = make_body(BodyShape(bmi=24.0, height_m=1.75, sex="male"))  # exactly a reference shape
    world = random_rigid(rng)
    pts, nrm, _cam = simulate_scan(body, "front", rng, world_from_body=world)
    return body, world, pts, nrm, register(pts, None, "front", seed=3)


def test_known_rigid_transform_is_recovered(rigid_case) -> None:
    body, world, _pts, _nrm, res = rigid_case
    rot_err = np.degrees(
        np.arccos(np.clip((np.trace(res.body_frame[:3, :3].T @ world[:3, :3]) - 1) / 2, -1, 1))
    )
    assert rot_err < 2.0
    assert np.linalg.norm(res.body_frame[:3, 3] - world[:3, 3]) < 0.015
    e = _err(res.landmarks, body.landmarks, world)
    assert set(e) == set(FRONT_LANDMARKS)
    assert max(e.values()) < 0.008
    assert res.verdict == "good", res.reasons
    assert res.fitness > 0.9 and res.residual_m < 0.004


def test_same_seed_same_result(rigid_case) -> None:
    _body, _world, pts, _nrm, res = rigid_case
    again = register(pts, None, "front", seed=3)
    for k in res.landmarks:
        assert np.allclose(again.landmarks[k], res.landmarks[k])
    assert again.fitness == res.fitness


@pytest.mark.parametrize(
    ("shape", "side", "seed"),
    [
        (BodyShape(bmi=33.0, height_m=1.66, sex="female"), "front", 5),
        (BodyShape(bmi=18.5, height_m=1.85, sex="male"), "back", 6),
    ],
)
def test_deformed_body_within_tolerance(shape: BodyShape, side: str, seed: int) -> None:
    rng = np.random.default_rng(seed)
    body = make_body(shape, rng, landmark_offset_m=(0.0, 0.0), shape_noise=0.06)
    world = random_rigid(rng)
    pts, nrm, _cam = simulate_scan(body, side, rng, world_from_body=world)  # type: ignore[arg-type]
    res = register(pts, nrm, side, seed=0)  # type: ignore[arg-type]
    e = _err(res.landmarks, body.landmarks, world)
    assert set(e) == set(FRONT_LANDMARKS if side == "front" else BACK_LANDMARKS)
    assert max(e.values()) < 0.015, e
    assert res.verdict == "good", res.reasons


@pytest.mark.parametrize("kind", ["box", "cylinder"])
def test_wrong_shape_is_doubtful(kind: str) -> None:
    import trimesh

    rng = np.random.default_rng(21)
    if kind == "box":
        m = trimesh.creation.box(extents=[0.36, 0.55, 0.24])
    else:
        m = trimesh.creation.cylinder(radius=0.16, height=0.55, sections=64)
        m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    shape = body_from_arrays(kind, np.asarray(m.vertices), np.asarray(m.faces), {})
    pts, _n, _c = simulate_scan(shape, "front", rng, world_from_body=random_rigid(rng))
    res = register(pts, None, "front")
    assert res.verdict == "doubtful" and res.reasons


def test_back_given_as_front_is_doubtful() -> None:
    rng = np.random.default_rng(8)
    body = make_body(BodyShape(bmi=26.0), rng)
    pts, _n, _c = simulate_scan(body, "back", rng, world_from_body=random_rigid(rng))
    res = register(pts, None, "front")
    assert res.verdict == "doubtful"


def test_bad_input_is_a_one_line_typed_error() -> None:
    good = np.random.default_rng(0).normal(size=(1000, 3)) * 0.2
    cases = [
        (np.zeros((0, 3)), "empty"),
        (np.full((1000, 3), np.nan), "NaN"),
        (good[:50], "at least"),
        (good * 1000.0, "millimetres"),
        (np.zeros((10, 2)), r"\(N, 3\)"),
    ]
    for pts, msg in cases:
        with pytest.raises(RegistrationInputError, match=msg) as exc:
            register(pts, None, "front")
        assert "\n" not in str(exc.value)
    with pytest.raises(RegistrationInputError, match="side"):
        register(good, None, "top")  # type: ignore[arg-type]


def test_read_point_cloud(tmp_path: Path, rigid_case) -> None:
    import open3d as o3d

    _b, _w, pts, nrm, _r = rigid_case
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pc.normals = o3d.utility.Vector3dVector(nrm)
    o3d.io.write_point_cloud(tmp_path / "scan.ply", pc)
    p, n = read_point_cloud(tmp_path / "scan.ply")
    assert p.shape == pts.shape and n is not None and np.allclose(p, pts, atol=1e-6)
    (tmp_path / "notes.ply").write_text("this is not a point cloud\n")
    with pytest.raises(RegistrationInputError, match="not a PLY"):
        read_point_cloud(tmp_path / "notes.ply")
    (tmp_path / "empty.xyz").write_text("")
    with pytest.raises(RegistrationInputError, match="no points"):
        read_point_cloud(tmp_path / "empty.xyz")
    with pytest.raises(RegistrationInputError, match="does not exist"):
        read_point_cloud(tmp_path / "missing.ply")
    (tmp_path / "scan.txt").write_text("1 2 3\n")
    with pytest.raises(RegistrationInputError, match="extension"):
        read_point_cloud(tmp_path / "scan.txt")


def test_manual_registration(rigid_case) -> None:
    body, world, pts, _n, _r = rigid_case
    clicked = {k: world[:3, :3] @ body.landmarks[k] + world[:3, 3] for k in FRONT_LANDMARKS}
    res = manual_registration(clicked, pts, "front")
    assert res.verdict == "good" and res.reasons == ("manual",)
    assert max(_err(res.landmarks, body.landmarks, world).values()) < 0.01
    with pytest.raises(RegistrationInputError, match="lacks landmarks"):
        manual_registration({"heart-aortic": clicked["heart-aortic"]}, pts, "front")


def test_paper_pipeline_runs(rigid_case) -> None:
    from auscultate.planning.body_model import reference_models

    body, world, pts, _n, _r = rigid_case
    # the reference model given is the patient's own shape (BMI 24 male), so the paper's pipeline
    # (global RANSAC + ICP on the reference, landmarks carried over) finds every landmark; measured
    # 6.7 mm worst landmark, fitness 0.58 (seeds 0-2 alike)
    res = register_paper_pipeline(pts, None, "front", reference_models()[1], seed=0)
    assert set(res.landmarks) == set(FRONT_LANDMARKS)
    assert max(_err(res.landmarks, body.landmarks, world).values()) < 0.01
    assert 0.5 < res.fitness <= 1.0


def test_cli_json_and_errors(tmp_path: Path, rigid_case) -> None:
    import open3d as o3d
    import typer
    from typer.testing import CliRunner

    from auscultate.planning.reg_cli import register_command

    _b, _w, pts, _n, res = rigid_case
    o3d.io.write_point_cloud(tmp_path / "scan.ply", o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)))
    app = typer.Typer()
    app.command()(register_command)
    runner = CliRunner()
    out = runner.invoke(app, [str(tmp_path / "scan.ply"), "--json"])
    assert out.exit_code == 0, out.output
    doc = json.loads(out.stdout)
    assert set(doc) >= {"landmarks", "fitness", "verdict", "seconds"}
    assert set(doc["landmarks"]) == set(FRONT_LANDMARKS) and doc["verdict"] == res.verdict
    table = runner.invoke(app, [str(tmp_path / "scan.ply")])
    assert table.exit_code == 0 and "heart-mitral" in table.stdout and "verdict" in table.stdout
    (tmp_path / "bad.ply").write_text("nope")
    bad = runner.invoke(app, [str(tmp_path / "bad.ply")])
    assert bad.exit_code == 2 and "error:" in bad.output and "Traceback" not in bad.output
    side = runner.invoke(app, [str(tmp_path / "scan.ply"), "--side", "top"])
    assert side.exit_code == 2
    known = runner.invoke(app, [str(tmp_path / "scan.ply"), "--json", "--sex", "male", "--height", "1.75"])
    assert known.exit_code == 0, known.output
    assert json.loads(known.stdout)["reference"].startswith("patient-male-h1.75")
    for bad_args in (["--sex", "m"], ["--height", "175"]):
        r = runner.invoke(app, [str(tmp_path / "scan.ply"), *bad_args])
        assert r.exit_code == 2 and "error:" in r.output and "Traceback" not in r.output, r.output


def test_patient_references_follow_the_record() -> None:
    from auscultate.planning.body_model import BodyModelError, patient_references

    child = patient_references(None, 1.31)
    assert {r.shape.sex for r in child} == {"male", "female"}
    assert all(r.shape.height_m == 1.31 and r.shape.bmi < 30 for r in child)
    adult = patient_references("female", 1.6)
    assert {r.shape.sex for r in adult} == {"female"} and max(r.shape.bmi for r in adult) >= 35
    assert patient_references("female", 1.6)[0] is adult[0]  # cached
    assert {r.shape.sex for r in patient_references("male", None)} == {"male"}
    with pytest.raises(BodyModelError, match="1.2..2.3"):
        patient_references("male", 0.8)


def test_known_height_registers_a_short_adult() -> None:
    """A 1.45 m woman (shorter than every built-in adult reference): with her height given the fit is as
    accurate as the blind one, and the reference used is hers."""
    rng = np.random.default_rng(4)
    body = make_body(BodyShape(bmi=27.0, height_m=1.45, sex="female"), rng)
    world = random_rigid(rng)
    pts, _n, _c = simulate_scan(body, "front", rng, world_from_body=world)
    res = register(pts, None, "front", seed=0, patient_sex="female", patient_height_m=1.45)
    assert res.reference.startswith("patient-female-h1.45")
    errs = _err(res.landmarks, body.landmarks, world)
    # landmark offsets of up to 2 cm are drawn on purpose (anatomy a scan cannot see)
    assert max(errs.values()) < 0.03
    with pytest.raises(RegistrationInputError, match="outside 1.2..2.3"):
        register(pts, None, "front", patient_height_m=3.0)


def test_a_child_by_the_record_is_always_doubtful() -> None:
    rng = np.random.default_rng(6)
    body = make_body(BodyShape(bmi=17.0, height_m=1.3, sex="male"), rng)
    pts, _n, _c = simulate_scan(body, "front", rng, world_from_body=random_rigid(rng))
    res = register(pts, None, "front", seed=0, patient_sex="male", patient_height_m=1.3)
    assert res.verdict == "doubtful"
    assert any("1.30 m tall" in r for r in res.reasons), res.reasons


def test_simulate_scan_frames_and_errors() -> None:
    from auscultate.planning.scan_sim import ScanSimError

    rng = np.random.default_rng(2)
    body = make_body(BodyShape())
    world = random_rigid(rng)
    pts, nrm, cam = simulate_scan(body, "back", rng, world_from_body=world, dropout=0.1)
    local = (pts - world[:3, 3]) @ world[:3, :3]
    assert np.mean(local[:, 2] < 0.01) > 0.97  # (almost) only the back is seen
    assert np.allclose(np.linalg.norm(nrm, axis=1), 1.0)
    assert np.mean(np.einsum("ij,ij->i", nrm, cam[:3, 3] - pts) > 0) > 0.99  # normals face the camera
    aims = [simulate_scan(body, "front", np.random.default_rng(s))[2][:3, 3][1] for s in range(4)]
    assert np.ptp(aims) > 0.01  # the camera height is random, not tied to a landmark
    with pytest.raises(ScanSimError):
        simulate_scan(body, "left", rng)  # type: ignore[arg-type]
    with pytest.raises(ScanSimError):
        simulate_scan(body, "front", rng, world_from_body=np.diag([2.0, 1, 1, 1]))


def test_user_reference_uses_paper_pipeline(tmp_path: Path, rigid_case) -> None:
    from auscultate.planning.body_model import ALL_LANDMARKS, load_reference

    body, _w, pts, _n, _r = rigid_case
    body.mesh.export(tmp_path / "ref.obj")
    lm = {"landmarks": {k: body.landmarks[k].tolist() for k in ALL_LANDMARKS}, "name": "user-ref"}
    (tmp_path / "ref.json").write_text(json.dumps(lm))
    ref = load_reference(tmp_path / "ref.obj", tmp_path / "ref.json")
    res = register(pts, None, "front", references=[ref])
    assert res.reference == "user-ref" and set(res.landmarks) == set(FRONT_LANDMARKS)


MH = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "body_meshes" / "makehuman_hm08"


@pytest.mark.skipif(not MH.is_dir(), reason="../shared/data/body_meshes/makehuman_hm08 absent")
def test_child_front_gets_a_child_model_and_adult_an_adult_one() -> None:
    """The MakeHuman 11-year-old's front: on the scan-to-model cost alone a 1.63 m female model won (heart
    points 6 cm off, its shoulders above the child's); the symmetric score must pick a child-size model and
    land every point within 35 mm, while the average adult male stays good, accurate and clear of the
    child test."""
    from auscultate.planning.reference.makehuman_hm08 import load_makehuman

    out = {}
    for name in ("mh_child_11y", "mh_male_young_average"):
        body = load_makehuman(MH / f"{name}.obj", MH / f"{name}_landmarks.json")
        rng = np.random.default_rng(5)
        world = random_rigid(rng)
        pts, _n, _c = simulate_scan(body, "front", rng, world_from_body=world)
        res = register(pts, None, "front", seed=0)
        out[name] = (res, max(_err(res.landmarks, body.landmarks, world).values()))
    child, child_err = out["mh_child_11y"]
    assert "-child" in child.reference or "-small" in child.reference, child.reference
    assert child_err < 0.035, (child.reference, child_err)
    adult, adult_err = out["mh_male_young_average"]
    assert adult.verdict == "good", adult.reasons
    assert "-child" not in adult.reference and "-small" not in adult.reference
    assert adult_err < 0.02
    assert adult.metrics["child_ratio"] > 1.08


def test_reverse_cost_penalises_a_model_running_past_the_scan() -> None:
    """The model-to-scan half of the fit score: the true shape at the true pose scores low; the same body
    25 % longer (its upper torso and neck base above the scanned shoulders) scores clearly higher."""
    from dataclasses import replace

    from auscultate.planning.body_model import _profile
    from auscultate.planning.reg_common import invert_transform, prepare_cloud
    from auscultate.planning.registration import _reverse_cost

    rng = np.random.default_rng(2)
    shape = BodyShape(bmi=18.0, height_m=1.32, sex="female")
    body = make_body(shape)
    world = random_rigid(rng)
    pts, _n, _c = simulate_scan(body, "front", rng, world_from_body=world)
    cloud = prepare_cloud(pts, None)
    b_s = invert_transform(world)
    true_prof, long_prof = _profile(shape), _profile(replace(shape, torso_scale=1.25))
    rev_true = _reverse_cost(cloud, true_prof, b_s, "front")
    rev_long = _reverse_cost(cloud, long_prof, b_s, "front")
    assert rev_true < 0.3
    assert rev_long > rev_true + 0.15, (rev_true, rev_long)
