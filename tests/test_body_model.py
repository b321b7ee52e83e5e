"""Parametric body models, reference set, user references and the MakeHuman landmark labels."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from auscultate.planning.body_model import (
    ALL_LANDMARKS,
    BodyModelError,
    BodyShape,
    load_reference,
    make_body,
    reference_models,
)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "body_meshes" / "makehuman_hm08"


def test_make_body_closed_outward_and_landmarks_on_surface() -> None:
    body = make_body(BodyShape(bmi=27.0, height_m=1.7, sex="female"))
    assert body.vertices.dtype == np.float64 and body.faces.dtype == np.int64
    assert body.mesh.is_watertight and body.mesh.is_winding_consistent
    assert body.mesh.volume > 0  # outward orientation
    assert set(ALL_LANDMARKS) <= set(body.landmarks)
    d = np.abs(body.mesh.nearest.signed_distance(np.array([body.landmarks[k] for k in ALL_LANDMARKS])))
    assert d.max() < 1e-6
    for k in ("heart-mitral", "nipple-l", "lung-front-upper-r"):
        n = body.landmark_normal(k)
        assert abs(np.linalg.norm(n) - 1) < 1e-9 and n[2] > 0.5  # front faces +z
    for k in ("lung-back-upper-l", "lung-back-lower-r"):
        assert body.landmark_normal(k)[2] < -0.5


def test_anatomy_left_right_and_order() -> None:
    lm = make_body(BodyShape()).landmarks
    assert lm["heart-aortic"][0] < 0 < lm["heart-pulmonic"][0]  # aortic: right sternal border (-x)
    assert lm["heart-mitral"][0] > lm["heart-tricuspid"][0] > 0
    assert lm["heart-aortic"][1] > lm["heart-tricuspid"][1] > lm["heart-mitral"][1]
    assert lm["nipple-l"][0] > 0 > lm["nipple-r"][0]
    assert lm["lung-back-upper-l"][0] > 0 and lm["lung-back-upper-l"][2] < 0


def test_shape_follows_bmi_and_sex() -> None:
    thin, heavy = make_body(BodyShape(bmi=18)), make_body(BodyShape(bmi=35))
    assert heavy.mesh.volume > 1.5 * thin.mesh.volume
    assert heavy.vertices[:, 2].max() > thin.vertices[:, 2].max()  # belly / chest further out
    f = make_body(BodyShape(bmi=24, sex="female", height_m=1.75))
    m = make_body(BodyShape(bmi=24, sex="male", height_m=1.75))
    assert f.profile is not None and m.profile is not None
    assert f.profile.bumps[0][2] > m.profile.bumps[0][2]  # breasts

    # female torsos: larger hip-to-waist ratio
    def hip_waist(p) -> float:
        return float(p.half_width(np.array(0.0)) / p.half_width(np.array(0.34 * p.length)))

    assert hip_waist(f.profile) > hip_waist(m.profile) + 0.05


def test_rng_perturbs_deterministically() -> None:
    a = make_body(BodyShape(), np.random.default_rng(1))
    b = make_body(BodyShape(), np.random.default_rng(1))
    c = make_body(BodyShape())
    assert np.array_equal(a.vertices, b.vertices)
    off = [np.linalg.norm(a.landmarks[k][:2] - c.landmarks[k][:2]) for k in ("heart-mitral", "heart-aortic")]
    assert 0.003 < max(off) < 0.04
    assert make_body(BodyShape()).shape == BodyShape()  # no rng: exact shape


def test_bad_shape_is_typed_error() -> None:
    with pytest.raises(BodyModelError, match="bmi"):
        make_body(BodyShape(bmi=5))
    with pytest.raises(ValueError, match="height"):
        make_body(BodyShape(height_m=175))


def test_reference_models_cached_and_varied() -> None:
    refs = reference_models()
    assert len(refs) >= 6 and refs[0] is reference_models()[0]
    assert {r.shape.sex for r in refs} == {"male", "female"}
    assert min(r.shape.bmi for r in refs) <= 20 and max(r.shape.bmi for r in refs) >= 34
    # a child-size model per sex, shorter than the small adults
    assert {r.shape.sex for r in refs if r.shape.height_m < 1.35} == {"male", "female"}
    assert min(r.profile.length for r in refs if r.profile is not None) < 0.43


def test_breast_drop_lowers_nipples_and_breasts_only() -> None:
    from auscultate.planning.body_model import _profile, landmark_xy

    base = BodyShape(bmi=30, height_m=1.6, sex="female")
    hung = BodyShape(bmi=30, height_m=1.6, sex="female", breast_drop=0.04)
    a, b = landmark_xy(_profile(base), base), landmark_xy(_profile(hung), hung)
    assert b["nipple-l"][1] == pytest.approx(a["nipple-l"][1] - 0.04)
    assert b["heart-aortic"] == a["heart-aortic"]  # the rib cage does not move
    bumps_a, bumps_b = _profile(base).bumps, _profile(hung).bumps
    assert bumps_b[0][1] == pytest.approx(bumps_a[0][1] - 0.04)
    with pytest.raises(BodyModelError, match="breast_drop"):
        BodyShape(breast_drop=0.5).validate()


def test_load_reference_round_trip_and_errors(tmp_path: Path) -> None:
    body = make_body(BodyShape(bmi=30))
    body.mesh.export(tmp_path / "ref.ply")
    lms: dict[str, object] = {k: body.landmarks[k].tolist() for k in ALL_LANDMARKS}
    lms["heart-mitral"] = {"vertex": 10}
    doc = {"name": "mine", "bmi": 30, "landmarks": lms}
    (tmp_path / "lm.json").write_text(json.dumps(doc))
    ref = load_reference(tmp_path / "ref.ply", tmp_path / "lm.json")
    assert ref.name == "mine" and ref.profile is None
    assert np.allclose(ref.landmarks["heart-aortic"], body.landmarks["heart-aortic"], atol=1e-6)
    assert np.allclose(ref.landmarks["heart-mitral"], body.vertices[10], atol=1e-6)
    del lms["nipple-l"]
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    with pytest.raises(BodyModelError, match="lacks landmarks: nipple-l"):
        load_reference(tmp_path / "ref.ply", tmp_path / "bad.json")
    (tmp_path / "notjson.json").write_text("{")
    with pytest.raises(BodyModelError, match="not valid JSON"):
        load_reference(tmp_path / "ref.ply", tmp_path / "notjson.json")
    (tmp_path / "junk.ply").write_text("hello")
    with pytest.raises(BodyModelError):
        load_reference(tmp_path / "junk.ply", tmp_path / "lm.json")
    with pytest.raises(BodyModelError, match="does not exist"):
        load_reference(tmp_path / "none.obj", tmp_path / "lm.json")


def test_makehuman_clinical_vertices_rederive() -> None:
    if not DATA.is_dir():
        pytest.skip(f"MakeHuman meshes not found at {DATA}")
    from auscultate.planning.reference.makehuman_hm08 import (
        CLINICAL_VERTICES,
        _read_obj,
        derive_clinical_vertices,
        load_makehuman,
    )

    obj = DATA / "mh_male_young_average.obj"
    joints = json.loads((DATA / "mh_male_young_average_landmarks.json").read_text())
    v, f = _read_obj(obj)
    assert derive_clinical_vertices(v, f, joints) == CLINICAL_VERTICES
    body = load_makehuman(DATA / "mh_female_old_heavy.obj", DATA / "mh_female_old_heavy_landmarks.json")
    assert set(ALL_LANDMARKS) <= set(body.landmarks)
    assert body.landmarks["heart-aortic"][0] < 0 < body.landmarks["heart-pulmonic"][0]
