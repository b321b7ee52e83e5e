"""Registration from the operator's clicked landmarks, for when the automatic verdict is doubtful.

    res = manual_registration({"heart-aortic": [x, y, z], ...}, points, "front")

The result is a :class:`~auscultate.planning.reg_common.RegistrationResult` with verdict "good" and
reason "manual"; missing or non-finite landmarks raise
:class:`~auscultate.planning.reg_common.RegistrationInputError`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from auscultate.logs.vocabulary import Side
from auscultate.planning.body_model import BodyModel, reference_models
from auscultate.planning.reg_common import RegistrationInputError, RegistrationResult, validate_scan
from auscultate.planning.types import BACK_LANDMARKS, FRONT_LANDMARKS


def manual_registration(
    landmarks: Mapping[str, np.ndarray | Sequence[float]],
    points: np.ndarray,
    side: Side,
    reference: BodyModel | None = None,
) -> RegistrationResult:
    """The operator's path when the verdict is doubtful: landmarks clicked in the scan frame.

    Every landmark of the side must be given (``FRONT_LANDMARKS`` or ``BACK_LANDMARKS``; nipples are
    optional). Points are snapped to the nearest scan point; the body frame is the least-squares rigid
    transform (Kabsch, ``scipy.spatial.transform.Rotation.align_vectors``) from the reference's landmarks
    to the clicked ones. The verdict is "good" with reason "manual".
    """
    pts, _ = validate_scan(points, None, side)
    need = [k for k in (FRONT_LANDMARKS if side == "front" else BACK_LANDMARKS) if not k.startswith("nipple")]
    missing = [k for k in need if k not in landmarks]
    if missing:
        raise RegistrationInputError("manual registration lacks landmarks: " + ", ".join(missing))
    ref = reference if reference is not None else reference_models()[1]
    tree = cKDTree(pts)
    out: dict[str, np.ndarray] = {}
    for k, v in landmarks.items():
        arr = np.asarray(v, dtype=np.float64)
        if arr.shape != (3,) or not np.all(np.isfinite(arr)):
            raise RegistrationInputError(f"landmark {k} must be a finite [x, y, z]")
        out[k] = pts[tree.query(arr)[1]]
    keys = [k for k in out if k in ref.landmarks]
    a = np.array([ref.landmarks[k] for k in keys])
    b = np.array([out[k] for k in keys])
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    rot, _ = Rotation.align_vectors(b - cb, a - ca)
    s_b = np.eye(4)
    s_b[:3, :3] = rot.as_matrix()
    s_b[:3, 3] = cb - s_b[:3, :3] @ ca
    return RegistrationResult(out, s_b, float("nan"), float("nan"), "good", ("manual",), "manual")
