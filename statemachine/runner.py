"""Run one exam end to end: output folder, session log, sinks, devices, summary.

This is what ``auscultate exam`` calls. It owns the side effects the exam itself must not have: the
output folder, the MCAP file, the Rerun recording, the WAV files of the best recordings and the
``summary.json``. Seeds, clock and config are passed in and recorded in the log's metadata.
"""

from __future__ import annotations

import datetime
import json
import platform
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

import numpy as np

from auscultate.adapters.contracts import Devices, SimClock
from auscultate.logs.codec import Event
from auscultate.logs.mcap_log import SessionLog
from auscultate.statemachine import machine
from auscultate.statemachine.config import ExamConfig
from auscultate.statemachine.exam import Components, Exam, ExamResult, one_blas_thread

PACKAGES = (
    "transitions", "rerun-sdk", "mcap", "numpy", "scipy", "open3d-cpu", "open3d", "scikit-learn",
    "librosa", "eclipse-zenoh", "noisereduce", "trimesh", "ikpy", "auscultate",
)


class UsageError(ValueError):
    """A mistake of the user's (bad folder, bad option); the CLI prints it on one line and exits 2."""


def package_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for p in PACKAGES:
        try:
            out[p] = importlib_metadata.version(p)
        except importlib_metadata.PackageNotFoundError:
            continue
    return out


def session_id_for(seed: int, cfg: ExamConfig) -> str:
    """Deterministic: the same seed and config give the same session id (and so the same bytes)."""
    return f"exam-s{seed}-{cfg.sha256()[:8]}"


def prepare_out(out: Path | None, default_name: str, force: bool) -> Path:
    """The output folder. An explicit ``--out`` that exists and is not empty needs ``--force``;
    without ``--out`` a fresh ``runs/<session>[-N]`` folder is chosen."""
    if out is None:
        base = Path("runs") / default_name
        cand, n = base, 1
        while cand.exists() and any(cand.iterdir()):
            n += 1
            cand = base.with_name(f"{base.name}-{n}")
        out = cand
    elif out.exists():
        if not out.is_dir():
            raise UsageError(f"--out {out} exists and is not a folder; give a folder path")
        if any(out.iterdir()) and not force:
            raise UsageError(f"--out {out} exists and is not empty; use --force to overwrite it or pick another folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(f"cannot create the output folder {out}: {e.strerror}") from None
    return out


@dataclass
class RunOptions:
    seed: int = 0
    out: Path | None = None
    force: bool = False
    connect: str | None = None
    tls: Path | None = None  # a cell folder (`auscultate cell init`) for --connect over mutual TLS
    rerun: str = "save"
    faults: Sequence[str] = ()
    bmi: float | None = None
    clean_sources: Path | None = None
    progress: Callable[[Event], None] | None = None
    operator: Any = None
    components: Components | None = None
    dry_run: bool = False  # statemachine/dryrun.py: approaches stop at a standoff, no press, no recording
    extra_metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    #: the wall clock, read once when the session starts (its UTC start goes into the log's metadata;
    #: the exam itself runs on ``clock``); ``None``: the system's
    wall_clock: Callable[[], datetime.datetime] | None = None
    host: str | None = None  # the host name for the metadata; None: this machine's
    code: dict[str, str] | None = None  # package version / git commit; None: read from this checkout
    #: the simulated cell: ``default`` or ``mujoco`` (:data:`auscultate.adapters.sim.WORLDS`)
    world: str = "default"


@dataclass
class RunOutcome:
    result: ExamResult
    out: Path
    session_id: str
    summary: dict[str, Any]
    log_path: Path
    rrd_path: Path | None
    sink_error: str | None


def run_exam(cfg: ExamConfig, opts: RunOptions) -> RunOutcome:
    """Run a complete exam with simulated devices (in process, or served over Zenoh with ``connect``)."""
    from auscultate.adapters.factory import make_devices

    if opts.dry_run:
        from auscultate.statemachine.dryrun import dry_run_config

        cfg = dry_run_config(cfg)
    sid = session_id_for(opts.seed, cfg)
    out = prepare_out(opts.out, sid, opts.force)
    clock = SimClock()
    devices, world = make_devices(
        "zenoh" if opts.connect else "sim",
        seed=opts.seed,
        clock=clock,
        connect=opts.connect,
        sample_rate=cfg.recording.sample_rate,
        bmi=opts.bmi,
        clean_sources=opts.clean_sources,
        operator=opts.operator,
        tls=opts.tls,
        world=opts.world,
    )
    patient = getattr(getattr(world, "patient", None), "pseudonym", "remote-patient")
    return run_with_devices(cfg, opts, devices, clock, out, sid, patient, world=world)


def run_with_devices(
    cfg: ExamConfig,
    opts: RunOptions,
    devices: Devices,
    clock: SimClock,
    out: Path,
    sid: str,
    patient: str,
    world: Any = None,
) -> RunOutcome:
    exam_holder: list[Exam] = []

    def state() -> str:
        return exam_holder[0].machine.state if exam_holder else "Idle"

    raw_arm = devices.arm  # the device client itself (fault injection wraps it): it holds the lease
    raw = devices.all()
    if opts.faults:
        from auscultate.adapters.faults import inject_faults, parse_fault

        devices = inject_faults(devices, [parse_fault(f) for f in opts.faults], state)
    from auscultate.logs import provenance as prov
    from auscultate.statemachine.exam import default_components

    started = (opts.wall_clock or prov.utc_now)()  # the one read of the wall clock (infrastructure)
    host = opts.host if opts.host is not None else prov.host_name()
    comp = opts.components or default_components()
    meta = {
        "session": prov.session_record(started, host),
        "provenance": prov.provenance_record(
            opts.code if opts.code is not None else prov.code_provenance(),
            cfg.sha256(),
            prov.model_ids(comp.estimators),
            _reference_ids(cfg) if opts.components is None else [],
        ),
        "exam": {
            "session_id": sid,
            "seed": str(opts.seed),
            "patient": patient,
            "devices": "zenoh" if opts.connect else "sim",
            "connect": opts.connect or "",
            "faults": json.dumps(list(opts.faults)),
            "bmi": "" if opts.bmi is None else str(opts.bmi),
            "dry_run": "true" if opts.dry_run else "false",
        },
        "protocol": {"config": cfg.to_json(), "sha256": cfg.sha256()},
        "machine": {"definition": json.dumps(machine.definition()), "mermaid": machine.mermaid()},
        "versions": package_versions(),
        "devices": {d.family: f"{type(d).__name__}:{d.device_id}" for d in devices.all()},
        **opts.extra_metadata,
    }
    if world is not None and hasattr(world, "describe"):
        meta["sim"] = {k: str(v) for k, v in world.describe().items()}
    log_path = out / "session.mcap"
    extra = None
    try:
        from auscultate.logs.foxglove import foxglove_views

        extra = foxglove_views
    except ImportError:
        pass
    sinks: list[Callable[[Event], None]] = []
    sink_errors: list[str] = []
    rerun_sink = None
    rrd_path: Path | None = None
    if opts.rerun != "none":
        from auscultate.logs.rerun_sink import RerunSink

        rrd_path = out / "session.rrd" if opts.rerun == "save" else None
        rerun_sink = RerunSink(
            opts.rerun, session_id=sid, path=rrd_path, on_error=sink_errors.append,  # type: ignore[arg-type]
            start_utc=meta["session"]["start_utc"],
        )
        sinks.append(rerun_sink.log)
    if opts.progress is not None:
        sinks.append(opts.progress)
    log = SessionLog(log_path, meta, extra_views=extra)
    try:
        devices.connect()
        log.add_metadata("device_identity", device_identities(raw))
        take_lease(raw_arm, sid)
        if opts.dry_run:
            from auscultate.statemachine.dryrun import dry_run_components

            comp = dry_run_components(comp)
        exam = Exam(cfg, devices, clock, seed=opts.seed, session_id=sid, patient=patient, sinks=sinks,
                    components=comp, on_event=log.write, dry_run=opts.dry_run)
        exam_holder.append(exam)
        with one_blas_thread():
            result = exam.run()
    finally:
        log.finish()
        if rerun_sink is not None:
            rerun_sink.close()
        devices.disconnect()
    summary = write_outputs(out, result, exam, sid, opts.seed)
    return RunOutcome(result, out, sid, summary, log_path, rrd_path, sink_errors[0] if sink_errors else None)


def _reference_ids(cfg: ExamConfig) -> list[dict[str, str]]:
    """The reference body models the registration chooses from (the built-in set, or the patient's when
    the protocol gives the sex or height), named and hashed."""
    from auscultate.logs.provenance import body_model_ids
    from auscultate.planning.body_model import patient_references, reference_models

    rc = cfg.registration
    if rc.patient_sex != "unknown" or rc.patient_height_m > 0:
        sex = rc.patient_sex if rc.patient_sex in ("male", "female") else None
        refs = patient_references(sex, rc.patient_height_m if rc.patient_height_m > 0 else None)  # type: ignore[arg-type]
    else:
        refs = reference_models()
    return body_model_ids(refs)


def device_identities(devices: Sequence[Any]) -> dict[str, str]:
    """Per device family, JSON of its identity once connected: implementation and id, and what the
    driver (or, over Zenoh, the device server) reports: driver, serial, firmware, SDK, the cell file's entry."""
    out = {}
    for d in devices:
        ident = getattr(d, "identity", None)
        info = {"implementation": type(d).__name__, "device_id": d.device_id}
        if isinstance(ident, dict):
            info.update({str(k): str(v) for k, v in ident.items()})
        out[d.family] = json.dumps(info, sort_keys=True)
    return out


def take_lease(arm: Any, sid: str) -> str | None:
    """Lease a remote arm for exam ``sid`` before anything moves (``ZenohArm.acquire_lease``); in-process
    devices have no lease. Another exam holding the arm is a :class:`UsageError` naming it (exit 2)."""
    from auscultate.adapters.contracts import DeviceFault

    acquire = getattr(arm, "acquire_lease", None)
    if not callable(acquire):
        return None
    try:
        return str(acquire(sid))
    except DeviceFault as e:
        if e.kind != "leased":
            raise
        raise UsageError(f"{e.detail}; this exam moved nothing") from None


def write_outputs(out: Path, result: ExamResult, exam: Exam, sid: str, seed: int) -> dict[str, Any]:
    """``summary.json`` and the best recording of each region as a WAV file."""
    import soundfile as sf

    regions: list[dict[str, Any]] = []
    landmark_of: dict[str, str] = {}
    for key, r in result.state.regions.items():
        wav = None
        a = result.best_audio.get(key)
        if a is not None:
            wav = f"best_{r.side}_{r.region}.wav"
            sf.write(out / wav, np.asarray(a.samples, np.float32), int(a.sample_rate), subtype="PCM_16")
        landmark_of[key] = r.region
        regions.append(
            {
                "side": r.side,
                "structure": r.structure,
                "region": r.region,
                "landmark": r.region,
                "attempts": r.attempts,
                "best_quality": r.best_quality,
                "best_location": list(r.best_point) if r.best_point is not None else None,
                "end_reason": r.reason,
                "wav": wav,
            }
        )
    q: list[float] = [float(r["best_quality"]) for r in regions if r["best_quality"] is not None]  # type: ignore[arg-type]
    summary = {
        "session_id": sid,
        "seed": seed,
        "patient": result.state.patient,
        "outcome": "done" if result.exit_code == 0 else "aborted",
        "reason": result.reason,
        "alarm": result.alarm,  # non-empty when the patient may not be free of the stethoscope
        "auscultations": result.state.auscultations,
        "sim_time_s": round(result.sim_time_s, 3),
        "avg_max_quality": float(np.mean(q)) if q else None,
        "min_max_quality": float(np.min(q)) if q else None,
        "regions": regions,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
