"""Derivation of the parametric body's mean shape (``_MALE`` / ``_FEMALE`` in planning.body_model).

Run ``python -m auscultate.planning.reference.calibrate_makehuman DATA_DIR`` with the MakeHuman HM08 meshes of
``shared/data/body_meshes/makehuman_hm08``. For the young average male (BMI taken as 22, 1.75 m) and
female (BMI 22, 1.63 m) it simulates front and back depth scans (3 camera poses each) of the mesh cropped
from the pelvis to the neck joint, puts them in the model frame (origin at the pelvis joint, coronal plane
2 cm in front of MakeHuman's z = 0), and fits the 4 x 12 control values (half width, front depth, back
depth, super-ellipse exponent) by the same robust Geman-McClure Levenberg-Marquardt as the registration,
with the pose fixed and a weak prior towards the hand-measured starting values. Arms are far from the
torso model and get almost no weight. It prints the arrays to paste into ``planning/body_model.py``.
Only these numbers are kept in the repository, never mesh data.
"""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from auscultate.planning import body_model as bm
from auscultate.planning.registration import _irls_lm, _radial_residual
from auscultate.planning.scan_sim import simulate_scan


def calibrate(data: Path, stem: str, sex: str, height: float, seed: int = 0) -> dict[str, tuple[float, ...]]:
    from auscultate.planning.reference.makehuman_hm08 import load_makehuman

    body = load_makehuman(data / f"{stem}.obj", data / f"{stem}_landmarks.json")
    joints = json.loads((data / f"{stem}_landmarks.json").read_text())
    rng = np.random.default_rng(seed)
    pts = []
    for side in ("front", "back"):
        for _ in range(3):
            p, _n, _c = simulate_scan(body, side, rng, noise_m=0.0, dropout=0.0)  # type: ignore[arg-type]
            pts.append(p[:: max(1, len(p) // 1500)])
    p = np.vstack(pts) - np.array([0.0, joints["joint-pelvis"][1], 0.02])
    shape = bm.BodyShape(bmi=22.0, height_m=height, sex=sex)  # type: ignore[arg-type]
    prof0 = bm._profile(shape)
    k = len(bm._U)
    x0 = np.concatenate([prof0.a_ctrl, prof0.df_ctrl, prof0.db_ctrl, prof0.exponent])
    lo = np.concatenate([np.full(3 * k, 0.02), np.full(k, 1.5)])
    hi = np.concatenate([np.full(3 * k, 0.4), np.full(k, 5.0)])
    sig = np.concatenate([np.full(3 * k, 0.03), np.full(k, 0.8)])
    scale = 0.004

    def prof_of(x: np.ndarray) -> bm.TorsoProfile:
        return replace(
            prof0, a_ctrl=x[:k], df_ctrl=x[k : 2 * k], db_ctrl=x[2 * k : 3 * k], exponent=x[3 * k :]
        )

    def fun(x: np.ndarray) -> np.ndarray:
        res = _radial_residual(prof_of(x), p) / scale
        return np.concatenate([res, np.sqrt(len(p) / 400.0) * (x - x0) / sig])

    x = _irls_lm(fun, x0, lo, hi, f_scale=0.01 / scale, max_iter=30, n_robust=len(p))
    out = {
        "a": tuple(float(v) for v in x[:k]),
        "df": tuple(float(v) for v in x[k : 2 * k]),
        "db": tuple(float(v) for v in x[2 * k : 3 * k]),
        "n": tuple(float(v) for v in x[3 * k :]),
    }
    res = np.abs(_radial_residual(prof_of(x), p))
    res0 = np.abs(_radial_residual(prof0, p))
    print(
        f"{stem}: share within 1 cm {np.mean(res0 < 0.01):.3f} -> {np.mean(res < 0.01):.3f}", file=sys.stderr
    )
    return out


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1 or not Path(args[0]).is_dir():
        print("usage: python -m auscultate.planning.reference.calibrate_makehuman DATA_DIR", file=sys.stderr)
        return 2
    data = Path(args[0])
    for stem, sex, h in (
        ("mh_male_young_average", "male", 1.75),
        ("mh_female_young_average", "female", 1.63),
    ):
        out = calibrate(data, stem, sex, h)
        for key, vals in out.items():
            print(f"{sex} {key}: ({', '.join(f'{v:.3f}' for v in vals)})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
