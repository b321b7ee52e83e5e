"""Clinical auscultation landmarks on the MakeHuman HM08 topology, labelled once as vertex indices.

The MakeHuman meshes in ``shared/data/body_meshes/makehuman_hm08/`` (CC0) share one topology, so a
landmark labelled as a vertex index on one body carries to all of them. The nipples are given by the data
set (``nipple-l/r_nearest_vertex``); the heart and lung points are derived here ONCE on
``mh_male_young_average`` by the clinical rules of :mod:`auscultate.planning.body_model` and stored in
:data:`CLINICAL_VERTICES` (``tests/test_body_model.py`` re-derives them when the data is present):

* ``L`` = neck joint height minus pelvis joint height, ``r = L / 0.56`` (rib-spacing scale), sternal notch
  height ``s`` = the clavicle joints' height, ``a = |x_nipple| / 0.60`` (the model's chest half width).
* Points (x, y) in the coronal plane with the same offsets as :func:`auscultate.planning.body_model.landmark_xy`
  (e.g. aortic ``(-0.028 r, s - 0.055 r)``, mitral ``(0.52 a, s - 0.19 r)``), cast onto the front
  surface along -z (back points along +z), then snapped to the nearest vertex.

These rules are also the male landmark rules of the parametric model; its female rules were measured on
``mh_female_young_average`` at the same vertices (``auscultate.planning.body_model._LANDMARK_RULES``), and its mean
shapes were fitted to the same two meshes (``calibrate_makehuman.py``). The other four bodies (thin tall
male, heavy male, old heavy female, 11-year-old) are unseen by the model. No mesh data is stored in the
repository: only these indices and this derivation.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from auscultate.planning.body_model import BodyModel, BodyModelError, BodyShape, body_from_arrays

#: Derived by :func:`derive_clinical_vertices` on mh_male_young_average (see the module docstring).
CLINICAL_VERTICES: dict[str, int] = {
    "heart-aortic": 1507,
    "heart-pulmonic": 8191,
    "heart-tricuspid": 10734,
    "heart-mitral": 8538,
    "lung-front-upper-r": 1391,
    "lung-front-upper-l": 8083,
    "lung-front-lower-r": 4098,
    "lung-front-lower-l": 10748,
    "lung-back-upper-r": 1581,
    "lung-back-upper-l": 8259,
    "lung-back-lower-r": 3997,
    "lung-back-lower-l": 10657,
    "nipple-l": 8454,
    "nipple-r": 1782,
}

# (x in units of r or a, "r"/"a", y offset below the notch in units of r, side)
_RULES: dict[str, tuple[float, str, float, str]] = {
    "heart-aortic": (-0.028, "r", 0.055, "front"),
    "heart-pulmonic": (0.028, "r", 0.055, "front"),
    "heart-tricuspid": (0.022, "r", 0.165, "front"),
    "heart-mitral": (0.52, "a", 0.190, "front"),
    "lung-front-upper-r": (-0.46, "a", 0.050, "front"),
    "lung-front-upper-l": (0.46, "a", 0.050, "front"),
    "lung-front-lower-r": (-0.72, "a", 0.225, "front"),
    "lung-front-lower-l": (0.72, "a", 0.225, "front"),
    "lung-back-upper-r": (-0.36, "a", 0.085, "back"),
    "lung-back-upper-l": (0.36, "a", 0.085, "back"),
    "lung-back-lower-r": (-0.48, "a", 0.245, "back"),
    "lung-back-lower-l": (0.48, "a", 0.245, "back"),
}


def _read_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    if not path.is_file():
        raise BodyModelError(f"{path} does not exist")
    m: Any = trimesh.load(path, process=False, force="mesh")
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def derive_clinical_vertices(vertices: np.ndarray, faces: np.ndarray, joints: dict) -> dict[str, int]:
    """Apply the clinical rules (module docstring) to one HM08 body; returns name -> vertex index."""
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    pel = float(joints["joint-pelvis"][1])
    neck = float(joints["joint-neck"][1])
    s = 0.5 * (float(joints["joint-l-clavicle"][1]) + float(joints["joint-r-clavicle"][1]))
    r = (neck - pel) / 0.56
    a = 0.5 * (abs(float(joints["nipple-l"][0])) + abs(float(joints["nipple-r"][0]))) / 0.60
    out: dict[str, int] = {}
    for name, (xf, unit, dy, side) in _RULES.items():
        x = xf * (r if unit == "r" else a)
        y = s - dy * r
        z0, dz = (1.0, -1.0) if side == "front" else (-1.0, 1.0)
        locs, _ray, _tri = mesh.ray.intersects_location(
            np.array([[x, y, z0]]), np.array([[0.0, 0.0, dz]]), multiple_hits=True
        )
        if len(locs) == 0:
            raise BodyModelError(f"no surface under landmark {name} at x={x:.3f}, y={y:.3f}")
        hit = locs[np.argmax(locs[:, 2] * -dz)]
        out[name] = int(np.argmin(np.linalg.norm(vertices - hit, axis=1)))
    out["nipple-l"] = int(joints["nipple-l_nearest_vertex"])
    out["nipple-r"] = int(joints["nipple-r_nearest_vertex"])
    return out


def load_makehuman(obj_path: Path, landmarks_path: Path, *, crop: bool = True) -> BodyModel:
    """One MakeHuman body as a :class:`BodyModel` in the body frame (same axes as the OBJ).

    Landmarks: the clinical points from :data:`CLINICAL_VERTICES` (vertex positions of this body), the
    nipples from the data set's displacement-weighted centres. With ``crop``, only the triangles between
    the pelvis joint and the neck joint are kept (the upper body a chest camera frames,
    arms included), so the mesh is open at both ends.
    """
    obj_path, landmarks_path = Path(obj_path), Path(landmarks_path)
    v, f = _read_obj(obj_path)
    if not landmarks_path.is_file():
        raise BodyModelError(f"{landmarks_path} does not exist")
    joints = json.loads(landmarks_path.read_text())
    idx = CLINICAL_VERTICES or derive_clinical_vertices(v, f, joints)
    lm = {k: v[i].copy() for k, i in idx.items() if not k.startswith("nipple")}
    lm["nipple-l"] = np.asarray(joints["nipple-l"], dtype=np.float64)
    lm["nipple-r"] = np.asarray(joints["nipple-r"], dtype=np.float64)
    if crop:
        lo = float(joints["joint-pelvis"][1])
        hi = float(joints["joint-neck"][1])
        keep = ((v[f][:, :, 1] >= lo) & (v[f][:, :, 1] <= hi)).all(axis=1)
        f = f[keep]
        used = np.unique(f)
        remap = np.full(len(v), -1, dtype=np.int64)
        remap[used] = np.arange(len(used))
        v, f = v[used], remap[f]
    return body_from_arrays(obj_path.stem, v, f, lm, BodyShape())
