"""Visual registration benchmark: landmark error, time, and the verdict's catch rate.

``auscultate bench registration [--subjects 30] [--trials 10] [--quick] [--no-baseline] [--json]``

* **Simulated bodies**: ``--subjects`` body types with BMI evenly spread over 17-36, alternating male and
  female, height uniform in 1.55-1.92 m (male) / 1.50-1.78 m (female), each with patient-specific shape
  noise (:func:`auscultate.planning.body_model.make_body` with an rng, landmark offsets off: the error measured is
  the registration's, not the anatomy's). Front and back scans by :func:`auscultate.planning.scan_sim.simulate_scan`
  (random "robot base" pose, camera aimed at a random point near the chest, 2 mm depth noise, 2 %
  dropouts). The simulated bodies come from the same parametric family as the references, so this part
  checks the pipeline, not the model's realism.
* **MakeHuman bodies** (``../shared/data/body_meshes/makehuman_hm08``, skipped with a note if absent): six
  real-shaped CC0 bodies (arms, neck, a child) cropped from the pelvis to the neck, clinical points from
  :data:`auscultate.planning.reference.makehuman_hm08.CLINICAL_VERTICES`, nipples as given. The body model's mean
  shapes and landmark rules were calibrated on ``mh_male_young_average`` and ``mh_female_young_average``,
  and the ptosis, child and symmetric-score rules of :mod:`auscultate.planning.registration` were tuned while looking
  at ``mh_female_old_heavy`` and ``mh_child_11y``; only the thin tall and the heavy male are unseen shapes.
* **Baseline, same run**: the paper's pipeline (:func:`auscultate.planning.paper_pipeline.register_paper_pipeline`,
  FPFH + RANSAC, ICP, trimesh ``nricp_amberg`` on a 600-vertex template of the BMI-24 male reference) on
  the MakeHuman front scans and on the first simulated subjects.
* **Patient record given**: the same MakeHuman bodies again with ``register(..., patient_sex=,
  patient_height_m=)`` from the data set's metadata (sex left unknown for the 11-year-old, whose phenotype
  is half way), i.e. the references of :func:`auscultate.planning.body_model.patient_references`; reported apart.
* **Verdict**: ``--trials`` scans each of a box, a plain cylinder and a back given as the front; the share
  judged doubtful, and the share of good registrations (max landmark error <= 0.035 m) judged doubtful.
  A registration is *wrong* when its max landmark error exceeds 0.035 m; none may be judged good.

* **Through the RealSense SDK** (``--realsense N``): the first ``N`` simulated bodies, both sides, scanned
  twice from the same camera pose, by the simulated camera and by the ``realsense-software`` camera
  (D435-like depth frames of the same posed body and a wall behind it, fed to a pyrealsense2
  ``software_device`` and read by the RealSense driver: librealsense's filters, ``rs.pointcloud``, 8
  frames averaged, the extrinsic, the room cropped at 1.6 m; :mod:`auscultate.adapters.sim.depth_render`).
  Target: its MAE within 0.002 m of the simulated camera's. Skipped with a note without pyrealsense2.

* **On the MuJoCo cell's camera** (``--world mujoco``, only this comparison; ``--subjects`` defaults to 4
  there): the first simulated bodies, both sides, each placed as an exam patient (the exam's placement
  rule, a random shift and yaw) and scanned with the same camera pose and noise stream by the default
  world's camera (Open3D on the mesh) and by the MuJoCo world's (``mj_multiRay`` into the height fields:
  :mod:`auscultate.adapters.sim.mujoco_world`), and once more with the table in the MuJoCo camera's view;
  each scan registered as the exam does (with its normals). Target: the MuJoCo camera's MAE within
  0.002 m of the default camera's. Also each camera's CPU time per scan (``time.process_time``).

Times are wall-clock (``time.perf_counter``) and CPU (``time.process_time``, all threads) seconds per
``register`` call, references already built; on a shared machine the wall time varies with the load.
Errors are Euclidean distances (m) in the scan frame between registered and true landmarks; MAE is over
all landmarks of all scans. The paper's figures (30 scanned males, BMI 17.8-34.9, nipples only) are printed
beside ours: MAE 0.0173 m, max 0.0389 m, 148-183 s per registration.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from auscultate.logs.vocabulary import Side

PAPER = {"mae_m": 0.0173, "max_m": 0.0389, "time_min_s": 148.0, "time_max_s": 183.0}
WRONG_M = 0.035
#: MakeHuman bodies the parametric model was calibrated on (its mean shapes and landmark rules).
CALIBRATION = frozenset({"mh_male_young_average", "mh_female_young_average"})
#: Bodies looked at while tuning the ptosis, child and symmetric-score rules: no longer unseen either.
TUNED_ON = frozenset({"mh_female_old_heavy", "mh_child_11y"})
SEEN = CALIBRATION | TUNED_ON
SIDES: tuple[Side, ...] = ("front", "back")
DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "body_meshes" / "makehuman_hm08"


@dataclass
class Trial:
    subject: str
    group: str  # "sim" | "makehuman"
    side: Side
    bmi: float | None
    errors: dict[str, float]
    verdict: str
    seconds: float
    cpu_seconds: float = 0.0
    reasons: list[str] = field(default_factory=list)

    @property
    def max_err(self) -> float:
        return max(self.errors.values())


def _errors(
    res_lm: dict[str, np.ndarray], truth: dict[str, np.ndarray], world: np.ndarray
) -> dict[str, float]:
    out = {}
    for k, v in res_lm.items():
        if k in truth:
            t = world[:3, :3] @ truth[k] + world[:3, 3]
            out[k] = float(np.linalg.norm(np.asarray(v) - t))
    return out


def _sim_bodies(n: int, seed: int):
    from auscultate.planning.body_model import BodyShape, make_body

    rng = np.random.default_rng(seed)
    bmis = np.linspace(17.0, 36.0, n)
    out = []
    for i, bmi in enumerate(bmis):
        sex: Literal["male", "female"] = "male" if i % 2 == 0 else "female"
        h = float(rng.uniform(1.55, 1.92) if sex == "male" else rng.uniform(1.50, 1.78))
        body = make_body(
            BodyShape(bmi=float(bmi), height_m=h, sex=sex),
            rng,
            name=f"sim-{i:02d}-{sex}-bmi{bmi:.1f}",
            landmark_offset_m=(0.0, 0.0),
        )
        out.append(body)
    return out


def _mh_bodies():
    from auscultate.planning.reference.makehuman_hm08 import load_makehuman

    if not DATA.is_dir():
        return []
    out = []
    for obj in sorted(DATA.glob("*.obj")):
        lm = obj.with_name(obj.stem + "_landmarks.json")
        if lm.is_file():
            out.append(load_makehuman(obj, lm))
    return out


def _mh_patient(name: str) -> dict:
    """The record a clinic would have: standing height, and sex unless the phenotype is in between."""
    meta = json.loads((DATA / "meshes_meta.json").read_text())["bodies"][name]
    g = float(meta["phenotype"]["gender"])
    sex = "male" if g > 0.75 else "female" if g < 0.25 else None
    return {"patient_sex": sex, "patient_height_m": float(meta["height_m"])}


def _shape_mesh(kind: str, rng: np.random.Generator):
    """A box or a plain cylinder of torso size, as a BodyModel without landmarks."""
    import trimesh

    from auscultate.planning.body_model import body_from_arrays

    if kind == "box":
        m = trimesh.creation.box(
            extents=[rng.uniform(0.3, 0.42), rng.uniform(0.45, 0.6), rng.uniform(0.18, 0.3)]
        )
    else:
        m = trimesh.creation.cylinder(
            radius=rng.uniform(0.13, 0.2), height=rng.uniform(0.45, 0.6), sections=64
        )
        m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    m.apply_translation([0, 0.28, 0])
    return body_from_arrays(kind, np.asarray(m.vertices), np.asarray(m.faces), {})


def run(n_subjects: int, n_trials: int, baseline: bool, seed: int, progress: bool) -> dict:
    from rich.progress import Progress

    from auscultate.planning.body_model import reference_models
    from auscultate.planning.paper_pipeline import register_paper_pipeline
    from auscultate.planning.registration import register
    from auscultate.planning.scan_sim import random_rigid, simulate_scan

    refs = reference_models()
    rng = np.random.default_rng(seed)
    sims = _sim_bodies(n_subjects, seed)
    mhs = _mh_bodies()
    trials: list[Trial] = []
    base_trials: list[Trial] = []
    patient_trials: list[Trial] = []
    verdict_rows: dict[str, list[str]] = {"box": [], "cylinder": [], "back-as-front": []}
    n_base_sim = min(4, len(sims)) if baseline else 0
    total = 2 * len(sims) + 4 * len(mhs) + 3 * n_trials + (len(mhs) + n_base_sim if baseline else 0)
    with Progress(disable=not progress, transient=True, console=None) as prog:
        task = prog.add_task("registration bench", total=total)

        def one(
            body,
            group: str,
            side: Side,
            bmi: float | None,
            base: bool = False,
            patient: dict | None = None,
        ) -> None:
            world = random_rigid(rng)
            pts, nrm, _cam = simulate_scan(body, side, rng, world_from_body=world)
            t0, c0 = time.perf_counter(), time.process_time()
            if base:
                res = register_paper_pipeline(pts, None, side, refs[1], seed=seed)
            else:
                res = register(pts, None, side, seed=seed, **(patient or {}))
            dt, dc = time.perf_counter() - t0, time.process_time() - c0
            tr = Trial(
                body.name, group, side, bmi, _errors(res.landmarks, body.landmarks, world), res.verdict, dt
            )
            tr.reasons = list(res.reasons)
            tr.cpu_seconds = dc
            (base_trials if base else patient_trials if patient is not None else trials).append(tr)
            prog.advance(task)

        for b in sims:
            for side in SIDES:
                one(b, "sim", side, b.shape.bmi)
        for b in mhs:
            for side in SIDES:
                one(b, "makehuman", side, None)
        for b in mhs:  # the same bodies with the patient's sex and height given, as a clinic's record would
            for side in SIDES:
                one(b, "makehuman", side, None, patient=_mh_patient(b.name))
        if baseline:
            for b in mhs:
                one(b, "makehuman", "front", None, base=True)
            for b in sims[:n_base_sim]:
                one(b, "sim", "front", b.shape.bmi, base=True)
        for k in range(n_trials):
            for kind in ("box", "cylinder"):
                shape = _shape_mesh(kind, rng)
                pts, _n, _c = simulate_scan(shape, "front", rng, world_from_body=random_rigid(rng))
                verdict_rows[kind].append(register(pts, None, "front", seed=seed).verdict)
                prog.advance(task)
            body = sims[(k * 7) % len(sims)] if k % 2 == 0 or not mhs else mhs[k % len(mhs)]
            pts, _n, _c = simulate_scan(body, "back", rng, world_from_body=random_rigid(rng))
            verdict_rows["back-as-front"].append(register(pts, None, "front", seed=seed).verdict)
            prog.advance(task)
    return _summarise(trials, base_trials, patient_trials, verdict_rows, have_mh=bool(mhs))


REALSENSE_MAE_MARGIN_M = 0.002


def realsense_pair(body, side: Side, rng: np.random.Generator, seed: int = 0) -> tuple[Trial, Trial]:
    """One body and side scanned from the same pose by the simulated camera and by ``realsense-software``;
    both registered: ``(simulated camera trial, realsense-software trial)``."""
    from auscultate.adapters.contracts import SimClock
    from auscultate.adapters.realsense import RealSenseCamera
    from auscultate.adapters.sim.depth_render import SimDepthSource
    from auscultate.logs.messages import ScanRequest
    from auscultate.planning.registration import register
    from auscultate.planning.scan_sim import random_rigid, simulate_scan

    world = random_rigid(rng)
    pts, _n, cam = simulate_scan(body, side, rng, world_from_body=world)
    src = SimDepthSource(body=body, world_from_body=world, extrinsic=cam, rng=rng)
    rs_cam = RealSenseCamera(extrinsic=cam, frames=8, clock=SimClock(), source=src, max_depth_m=1.6)
    rs_cam.connect()
    try:
        rs_pts = rs_cam.scan(ScanRequest(side=side)).points.astype(np.float64)
    finally:
        rs_cam.disconnect()
    out = []
    for group, p in (("sim", pts), ("realsense-software", rs_pts)):
        t0, c0 = time.perf_counter(), time.process_time()
        res = register(p, None, side, seed=seed)
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        tr = Trial(body.name, group, side, body.shape.bmi, _errors(res.landmarks, body.landmarks, world), res.verdict, dt)
        tr.cpu_seconds, tr.reasons = dc, list(res.reasons)
        out.append(tr)
    return out[0], out[1]


def run_realsense(n_subjects: int, seed: int) -> dict:
    """The ``--realsense`` comparison (module docstring): per-camera stats and the MAE difference."""
    try:
        import pyrealsense2  # noqa: F401
    except ImportError as e:
        return {"skipped": f"pyrealsense2 is not installed ({e}); pip install 'auscultate[realsense]'"}
    rng = np.random.default_rng(seed + 25)
    sim, rs = [], []
    for b in _sim_bodies(max(n_subjects, 1), seed)[:n_subjects]:
        for side in SIDES:
            a, r = realsense_pair(b, side, rng, seed)
            sim.append(a)
            rs.append(r)
    st_sim, st_rs = _stats(sim), _stats(rs)
    diff = st_rs["mae_m"] - st_sim["mae_m"]
    return {
        "sim_camera": st_sim,
        "realsense_software": st_rs,
        "mae_diff_m": diff,
        "margin_m": REALSENSE_MAE_MARGIN_M,
        "within_margin": bool(abs(diff) <= REALSENSE_MAE_MARGIN_M),
        "judged_good": f"{sum(t.verdict == 'good' for t in rs)}/{len(rs)}",
        "per_scan": [_trial_row(t) for t in sim + rs],
    }


def _print_realsense(rsum: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    con = Console()
    if "skipped" in rsum:
        con.print(f"[yellow]realsense comparison skipped: {rsum['skipped']}[/yellow]")
        return
    tab = Table(title="Same bodies and poses: simulated camera vs realsense-software (pyrealsense2)")
    for col in ("camera", "scans", "MAE", "max", "median s"):
        tab.add_column(col)
    for name, k in (("simulated camera", "sim_camera"), ("realsense-software", "realsense_software")):
        st = rsum[k]
        tab.add_row(name, str(st["n"]), f"{st['mae_m']:.4f}", f"{st['max_m']:.4f}", f"{st['time_median_s']:.2f}")
    con.print(tab)
    con.print(
        f"realsense-software MAE - simulated camera MAE: {rsum['mae_diff_m'] * 1000:+.2f} mm "
        f"(target within {rsum['margin_m'] * 1000:.0f} mm: {'yes' if rsum['within_margin'] else 'NO'}); "
        f"judged good {rsum['judged_good']}"
    )


WORLD_MAE_MARGIN_M = 0.002
#: the cameras of ``--world mujoco``: name -> (world, the table in the MuJoCo camera's view)
WORLD_CAMERAS = {"default": ("default", False), "mujoco": ("mujoco", False), "mujoco, table in view": ("mujoco", True)}


def run_world(n_subjects: int, seed: int) -> dict:
    """The ``--world mujoco`` comparison (module docstring): per-camera stats, scan CPU and the MAE difference."""
    try:
        import mujoco  # noqa: F401
    except ImportError as e:
        return {"skipped": f"mujoco is not installed ({e}); pip install 'auscultate[mujoco]'"}
    import math
    from dataclasses import replace

    from auscultate.adapters.contracts import SimClock
    from auscultate.adapters.sim.camera import SimCamera
    from auscultate.adapters.sim.mujoco_world import MujocoWorld
    from auscultate.adapters.sim.patient import Patient, world_from_body_for
    from auscultate.adapters.sim.world import SimWorld
    from auscultate.logs.messages import ScanRequest
    from auscultate.planning.registration import register

    trials: dict[str, list[Trial]] = {k: [] for k in WORLD_CAMERAS}
    scan_cpu: dict[str, list[float]] = {k: [] for k in WORLD_CAMERAS}
    for i, body in enumerate(_sim_bodies(max(n_subjects, 1), seed)[:n_subjects]):
        rng = np.random.default_rng([seed, i, 0x3D])
        poses: dict[str, np.ndarray] = {}
        for side in SIDES:
            dx, dy = rng.uniform(-0.015, 0.015, size=2)
            poses[side] = world_from_body_for(body, side, float(dx), float(dy), math.radians(float(rng.uniform(-4, 4))))
        patient = replace(Patient.generate(seed + i), body=body, world_from_body=poses)
        for name, (kind, table) in WORLD_CAMERAS.items():
            w = (MujocoWorld(patient, SimClock(), seed + i, camera_sees_table=table) if kind == "mujoco"
                 else SimWorld(patient, SimClock(), seed + i))
            for k, side in enumerate(SIDES):
                w.rngs["camera"] = np.random.default_rng([seed, i, k])  # the same camera pose and noise in each world
                c0 = time.process_time()
                pc = SimCamera(w).scan(ScanRequest(side=side))
                scan_cpu[name].append(time.process_time() - c0)
                t0, c0 = time.perf_counter(), time.process_time()
                res = register(np.asarray(pc.points, np.float64), np.asarray(pc.normals, np.float64), side, seed=seed)
                dt, dc = time.perf_counter() - t0, time.process_time() - c0
                tr = Trial(body.name, name, side, body.shape.bmi, _errors(res.landmarks, body.landmarks, poses[side]),
                           res.verdict, dt)
                tr.cpu_seconds, tr.reasons = dc, list(res.reasons)
                trials[name].append(tr)
    cams = {}
    for name, ts in trials.items():
        st = _stats(ts)
        st["judged_good"] = f"{sum(t.verdict == 'good' for t in ts)}/{len(ts)}"
        st["scan_cpu_median_ms"] = 1000 * float(np.median(scan_cpu[name]))
        cams[name] = st
    diff = cams["mujoco"]["mae_m"] - cams["default"]["mae_m"]
    return {
        "cameras": cams,
        "mae_diff_m": diff,
        "margin_m": WORLD_MAE_MARGIN_M,
        "within_margin": bool(abs(diff) <= WORLD_MAE_MARGIN_M),
        "per_scan": [_trial_row(t) for ts in trials.values() for t in ts],
    }


def _print_world(wsum: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    con = Console()
    if "skipped" in wsum:
        con.print(f"[yellow]MuJoCo camera comparison skipped: {wsum['skipped']}[/yellow]")
        return
    tab = Table(title="Same bodies, poses and noise: the default camera (Open3D, mesh) vs the MuJoCo camera (mj_multiRay)")
    for col in ("camera", "scans", "MAE", "max", "judged good", "scan CPU ms", "x default"):
        tab.add_column(col)
    base = wsum["cameras"]["default"]["scan_cpu_median_ms"]
    for name, st in wsum["cameras"].items():
        tab.add_row(name, str(st["n"]), f"{st['mae_m']:.4f}", f"{st['max_m']:.4f}", st["judged_good"],
                    f"{st['scan_cpu_median_ms']:.0f}", f"{st['scan_cpu_median_ms'] / base:.2f}")
    con.print(tab)
    con.print(
        f"MuJoCo camera MAE - default camera MAE: {wsum['mae_diff_m'] * 1000:+.2f} mm "
        f"(target within {wsum['margin_m'] * 1000:.0f} mm: {'yes' if wsum['within_margin'] else 'NO'})"
    )


def _stats(trials: list[Trial], names: tuple[str, ...] | None = None) -> dict:
    errs = [e for t in trials for k, e in t.errors.items() if names is None or k in names]
    secs = [t.seconds for t in trials]
    cpu = [t.cpu_seconds for t in trials]
    if not errs:
        return {"n": 0}
    return {
        "n": len(trials),
        "mae_m": float(np.mean(errs)),
        "max_m": float(np.max(errs)),
        "time_median_s": float(np.median(secs)),
        "time_max_s": float(np.max(secs)),
        "cpu_median_s": float(np.median(cpu)),
        "cpu_max_s": float(np.max(cpu)),
    }


def _trial_row(t: Trial) -> dict:
    return {
        "subject": t.subject,
        "group": t.group,
        "side": t.side,
        "bmi": t.bmi,
        "errors_m": t.errors,
        "max_m": t.max_err,
        "verdict": t.verdict,
        "reasons": t.reasons,
        "seconds": t.seconds,
        "cpu_seconds": t.cpu_seconds,
    }


def _summarise(
    trials: list[Trial],
    base: list[Trial],
    patient: list[Trial],
    verdicts: dict[str, list[str]],
    have_mh: bool,
) -> dict:
    nip = ("nipple-l", "nipple-r")
    groups = {
        "all": _stats(trials),
        "sim": _stats([t for t in trials if t.group == "sim"]),
        "makehuman": _stats([t for t in trials if t.group == "makehuman"]),
        "makehuman_unseen": _stats(
            [t for t in trials if t.group == "makehuman" and t.subject not in SEEN]
        ),
        "makehuman_unseen_judged_good": _stats(
            [
                t
                for t in trials
                if t.group == "makehuman" and t.subject not in SEEN and t.verdict == "good"
            ]
        ),
        "makehuman_nipples": _stats([t for t in trials if t.group == "makehuman" and t.side == "front"], nip),
        "baseline_makehuman_nipples": _stats([t for t in base if t.group == "makehuman"], nip),
        "baseline_makehuman_front": _stats([t for t in base if t.group == "makehuman"]),
        "baseline_sim_front": _stats([t for t in base if t.group == "sim"]),
        "makehuman_patient_given": _stats(patient),
        "makehuman_patient_given_judged_good": _stats([t for t in patient if t.verdict == "good"]),
        "ours_sim_front_same_subjects": _stats(
            [
                t
                for t in trials
                if t.group == "sim" and t.side == "front" and t.subject in {b.subject for b in base}
            ]
        ),
    }
    good = [t for t in trials if t.max_err <= WRONG_M]
    wrong = [t for t in trials if t.max_err > WRONG_M]
    caught = {
        k: (float(np.mean([v == "doubtful" for v in vs])) if vs else float("nan"))
        for k, vs in verdicts.items()
    }
    caught["good_judged_doubtful"] = (
        float(np.mean([t.verdict == "doubtful" for t in good])) if good else float("nan")
    )
    overall = groups["all"]
    return {
        "subjects": len({t.subject for t in trials}),
        "scans": len(trials),
        "mae_m": overall.get("mae_m"),
        "max_m": overall.get("max_m"),
        "time_median_s": overall.get("time_median_s"),
        "time_max_s": overall.get("time_max_s"),
        "wrong_judged_good": sum(1 for t in wrong if t.verdict == "good"),
        "wrong": len(wrong),
        "patient_given_wrong_judged_good": sum(
            1 for t in patient if t.max_err > WRONG_M and t.verdict == "good"
        ),
        "groups": groups,
        "verdict_doubtful_rate": caught,
        "makehuman_present": have_mh,
        "paper": PAPER,
        "per_subject": [_trial_row(t) for t in trials],
        "per_subject_patient_given": [_trial_row(t) for t in patient],
    }


def _print(summary: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    con = Console()
    g = summary["groups"]
    tab = Table(title="Registration: landmark error (m) and time (s) per registration")
    for col in ("set", "scans", "MAE", "max", "median s", "max s", "median CPU s"):
        tab.add_column(col)

    def row(name: str, s: dict) -> None:
        if s.get("n", 0) == 0:
            tab.add_row(name, "0", "-", "-", "-", "-", "-")
            return
        tab.add_row(
            name,
            str(s["n"]),
            f"{s['mae_m']:.4f}",
            f"{s['max_m']:.4f}",
            f"{s['time_median_s']:.2f}",
            f"{s['time_max_s']:.2f}",
            f"{s['cpu_median_s']:.2f}",
        )

    row("ours, all scans", g["all"])
    row("ours, simulated (front+back)", g["sim"])
    row("ours, MakeHuman (front+back)", g["makehuman"])
    row(f"ours, MakeHuman unseen {6 - len(SEEN)} bodies", g["makehuman_unseen"])
    row("ours, MakeHuman unseen, judged good", g["makehuman_unseen_judged_good"])
    row("ours, MakeHuman nipples (front)", g["makehuman_nipples"])
    row("ours, MakeHuman, patient's sex + height given", g["makehuman_patient_given"])
    row("baseline (paper pipeline), MakeHuman nipples", g["baseline_makehuman_nipples"])
    row("baseline, MakeHuman front, all landmarks", g["baseline_makehuman_front"])
    row("baseline, simulated front", g["baseline_sim_front"])
    row("ours, same simulated fronts", g["ours_sim_front_same_subjects"])
    tab.add_row(
        "paper (30 males, nipples)",
        "30",
        f"{PAPER['mae_m']:.4f}",
        f"{PAPER['max_m']:.4f}",
        "148-183",
        "183",
        "-",
    )
    con.print(tab)
    b, o = g["baseline_makehuman_nipples"], g["makehuman_nipples"]
    if b.get("n") and o.get("n"):
        con.print(
            f"MakeHuman nipples, ours / baseline: MAE x{o['mae_m'] / b['mae_m']:.2f}, "
            f"median time x{o['time_median_s'] / b['time_median_s']:.2f}"
        )
    if not summary["makehuman_present"]:
        con.print(f"[yellow]MakeHuman meshes not found at {DATA}; that part was skipped[/yellow]")
    v = summary["verdict_doubtful_rate"]
    vt = Table(title="Verdict: share judged doubtful")
    vt.add_column("case")
    vt.add_column("doubtful")
    vt.add_column("target")
    vt.add_row("box given as front", f"{v['box']:.0%}", ">= 90%")
    vt.add_row("cylinder given as front", f"{v['cylinder']:.0%}", ">= 90%")
    vt.add_row("back given as front", f"{v['back-as-front']:.0%}", ">= 90%")
    vt.add_row("good registrations (max err <= 0.035 m)", f"{v['good_judged_doubtful']:.0%}", "<= 10%")
    con.print(vt)
    con.print(
        f"wrong registrations (max err > {WRONG_M} m): {summary['wrong']}, of which judged good: "
        f"{summary['wrong_judged_good']} (target 0)"
    )
    con.print(
        "with the patient's sex and height given, wrong registrations judged good: "
        f"{summary['patient_given_wrong_judged_good']}"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="auscultate bench registration", description=__doc__.split("\n")[0])
    ap.add_argument("--subjects", type=int, default=None, help="simulated body types (BMI 17-36; 30, or 4 with --world mujoco)")
    ap.add_argument("--trials", type=int, default=10, help="box / cylinder / back-as-front scans each")
    ap.add_argument("--quick", action="store_true", help="6 subjects, 4 trials (a smoke run)")
    ap.add_argument("--no-baseline", action="store_true", help="skip the paper-pipeline baseline")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--realsense", type=int, default=0, metavar="N",
                    help="also compare the simulated camera with realsense-software on N simulated bodies")
    ap.add_argument("--realsense-only", action="store_true", help="run only the --realsense comparison")
    ap.add_argument("--world", choices=("default", "mujoco"), default="default",
                    help="mujoco: run only the comparison of the default and the MuJoCo world's cameras")
    a = ap.parse_args(argv)
    if a.world == "mujoco":
        n = 4 if a.subjects is None else a.subjects
        if n < 1:
            print("error: --subjects must be >= 1", file=sys.stderr)
            return 2
        wsum = run_world(n, a.seed)
        print(json.dumps(wsum)) if a.json else _print_world(wsum)
        return 0
    if a.subjects is None:
        a.subjects = 30
    if a.realsense < 0 or (a.realsense_only and a.realsense < 1):
        print("error: --realsense N needs N >= 1 (with --realsense-only too)", file=sys.stderr)
        return 2
    if a.realsense_only:
        rsum = run_realsense(a.realsense, a.seed)
        print(json.dumps(rsum)) if a.json else _print_realsense(rsum)
        return 0
    n_sub, n_tri = (6, 4) if a.quick else (a.subjects, a.trials)
    if n_sub < 1 or n_tri < 0:
        print("error: --subjects must be >= 1 and --trials >= 0", file=sys.stderr)
        return 2
    summary = run(n_sub, n_tri, not a.no_baseline, a.seed, progress=sys.stderr.isatty())
    if a.realsense:
        summary["realsense"] = run_realsense(a.realsense, a.seed)
    if a.json:
        print(json.dumps(summary))
    else:
        _print(summary)
        if a.realsense:
            _print_realsense(summary["realsense"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
