"""``auscultate``: the command line of the robotic auscultation exam.

Every user mistake (missing file, bad value, non-empty output folder, a file that is not a log)
prints one line, ``error: ...``, and exits with code 2; an aborted exam exits 3; a done exam 0.
"""

from __future__ import annotations

import functools
import importlib
import json
import math
import re
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

app = typer.Typer(
    help="Robotic heart and lung auscultation exams (Zhu, Smith, Hauser, RA-L 2022): simulated or real "
    "devices over Zenoh, an event log in MCAP, audit in Rerun, deterministic replay.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
err = Console(stderr=True)
out = Console()

EXIT_USAGE = 2
TLS_HELP = ("Cell folder of `auscultate cell init`: mutual TLS with this command's certificate and the cell's "
            "access list (needed for a tls/ or non-loopback endpoint).")


@functools.cache
def _user_errors() -> tuple[type[BaseException], ...]:
    from auscultate.logs.codec import CodecError
    from auscultate.logs.mcap_log import LogError
    from auscultate.statemachine.config import ConfigError
    from auscultate.statemachine.runner import UsageError

    errs: list[type[BaseException]] = [ConfigError, UsageError, LogError, CodecError, FileNotFoundError]
    for mod, name in (
        ("auscultate.replay.replayer", "ReplayError"),
        ("auscultate.adapters.faults", "FaultSpecError"),
        ("auscultate.adapters.zenoh.cli", "DevicesCommandError"),
        ("auscultate.adapters.factory", "DeviceConfigError"),
        ("auscultate.adapters.safety", "SafetyConfigError"),
        ("auscultate.planning.reg_common", "RegistrationInputError"),
        ("auscultate.estimators.core", "AudioError"),
        ("auscultate.estimators.core", "ModelError"),
        ("auscultate.estimators.datasets", "DatasetError"),
        ("auscultate.estimators.train", "TrainError"),
        ("auscultate.adapters.sim.patient", "PatientError"),
        ("auscultate.adapters.sim.sound", "SoundSynthesisError"),
        ("auscultate.adapters.zenoh.config", "ZenohConfigError"),
        ("auscultate.adapters.zenoh.secure", "SecureConfigError"),
        ("auscultate.logs.rerun_sink", "RerunSinkConfigError"),
    ):
        try:
            errs.append(getattr(importlib.import_module(mod), name))
        except (ImportError, AttributeError):
            pass
    return tuple(errs)


def fail(msg: str, code: int = EXIT_USAGE) -> None:
    _error_line(msg)
    raise typer.Exit(code)


def _error_line(msg: object) -> None:
    """``error: MSG`` on stderr, on one line (never wrapped; brackets in MSG are text, not markup)."""
    err.print(f"[bold red]error:[/] {escape(_one_line(msg))}", highlight=False, soft_wrap=True)


def _one_line(msg: object) -> str:
    """A message on one line: whitespace (newlines) collapsed; the Rust source location that zenoh appends
    to its errors (`` at /root/.cargo/.../x.rs:12.``) dropped."""
    text = re.sub(r"\s+at \S+\.rs:\d+\.?", "", str(msg))
    return " ".join(text.split())


#: seeds are passed on to Open3D's RANSAC, whose seed is a C int
SEED_MAX = 2**31 - 1
#: no integer option of this CLI means more than this; a larger one is refused before anything runs
INT_LIMIT = 2**31 - 1


def _check_seed(seed: int) -> None:
    if not 0 <= seed <= SEED_MAX:
        fail(f"--seed {seed}: out of range; allowed 0..{SEED_MAX}")


def _check_world(world: str, remote: bool) -> None:
    """The simulated cell named by --world exists (and its engine is installed); checked before any work."""
    from auscultate.adapters.sim import WORLDS

    if world not in WORLDS:
        fail(f"--world {world!r}: unknown; use one of {', '.join(WORLDS)}")
    if remote and world != "default":
        fail(f"--world {world} applies to in-process devices; with --connect, start them with "
             f"`auscultate devices --sim --world {world}`")
    if world == "mujoco":
        import importlib.util

        if importlib.util.find_spec("mujoco") is None:
            fail("--world mujoco needs the MuJoCo engine: pip install 'auscultate[mujoco]'")


def _check_writable_file(path: Path, opt: str) -> None:
    """Fail unless ``path`` can be created or overwritten as a file (checked before any work is done)."""
    if path.is_dir():
        fail(f"{opt} {path} is a folder; give a file name")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        fail(f"{opt} {path}: the folder {parent} does not exist or is not a folder")
    try:
        with tempfile.TemporaryFile(dir=parent):
            pass
        if path.exists():
            with open(path, "ab"):
                pass
    except OSError as e:
        fail(f"{opt} {path}: cannot write there ({e.strerror or e})")


def _check_writable_dir(path: Path, opt: str) -> None:
    """Fail unless files can be written in ``path`` (or in the nearest existing parent that would hold it)."""
    from auscultate.checks import unwritable_dir

    problem = unwritable_dir(path, opt)
    if problem is not None:
        fail(problem)


def _check_clean_sources(folder: Path) -> None:
    from auscultate.adapters.sim.sound import SoundSynthesisError, load_clean_sources

    for structure in ("heart", "lung"):
        try:
            load_clean_sources(folder, structure)  # type: ignore[arg-type]
        except SoundSynthesisError as e:
            fail(f"--clean-sources: {e}")


# ------------------------------------------------------------------------------------------ exam
def _progress_printer(quiet: bool) -> Any:
    """The exam's progress lines on stderr: one formatter per event type (types not listed print nothing)."""
    from auscultate.logs import messages as m

    def transition(t: float, p: m.Transition) -> str | None:
        if p.dest not in ("Scan", "Register", "Review", "Plan", "Done", "Abort"):
            return None
        return f"[dim]{t:7.1f} s[/]  [cyan]{p.dest:<8}[/] {p.phase}"

    def registration(t: float, p: m.Registration) -> str:
        return (f"[dim]{t:7.1f} s[/]  registration {p.side}: fitness {p.fitness:.2f}, residual "
                f"{p.residual_m * 1000:.1f} mm, [bold]{p.verdict}[/] ({p.reference})")

    def quality(t: float, p: m.QualityEstimated) -> str:
        return (f"[dim]{t:7.1f} s[/]  {p.structure:<5} {p.region:<20} attempt {p.attempt}: quality "
                f"[bold]{p.quality:.2f}[/]{' ' + ','.join(p.flags) if p.flags else ''}")

    def region_done(t: float, p: m.RegionDone) -> str:
        bq = "-" if p.best_quality is None else f"{p.best_quality:.2f}"
        return f"[dim]{t:7.1f} s[/]  [green]region done[/] {p.region} ({p.reason}), best {bq}"

    def warning(t: float, p: Any) -> str | None:
        if isinstance(p, m.Note) and p.level not in ("warning", "error"):
            return None
        return f"[dim]{t:7.1f} s[/]  [yellow]{p.TYPE}[/] {getattr(p, 'detail', '') or getattr(p, 'text', '')}"

    lines: dict[type, Any] = {
        m.Transition: transition,
        m.Registration: registration,
        m.QualityEstimated: quality,
        m.RegionDone: region_done,
        m.DeviceFault: warning,
        m.SafetyAction: warning,
        m.Note: warning,
    }

    def show(ev: Any) -> None:
        fmt = None if quiet else lines.get(type(ev.payload))
        line = fmt(ev.t_ns / 1e9, ev.payload) if fmt is not None else None
        if line is not None:
            err.print(line, highlight=False)

    return show


def summary_table(summary: dict[str, Any]) -> Table:
    t = Table(title=f"Exam {summary['session_id']}: {summary['outcome']}", show_lines=False, box=None, pad_edge=False)
    for c in ("side", "landmark (region)", "tries", "best q", "best location x y z (m)", "ended"):
        t.add_column(c, justify="right" if c in ("tries", "best q") else "left", no_wrap=True)
    for r in summary["regions"]:
        loc = "-" if r["best_location"] is None else " ".join(f"{v:6.3f}" for v in r["best_location"])
        bq = "-" if r["best_quality"] is None else f"{r['best_quality']:.2f}"
        t.add_row(r["side"], r["landmark"], str(r["attempts"]), bq, loc, r["end_reason"])
    return t


@app.command()
def exam(
    seed: Annotated[int, typer.Option(help="Seed of the simulated patient and of every random choice.")] = 0,
    out_dir: Annotated[Path | None, typer.Option("--out", help="Output folder (default: runs/<session>).")] = None,
    config: Annotated[Path | None, typer.Option(help="Exam protocol, a TOML file (see `auscultate config`).")] = None,
    set_: Annotated[list[str] | None, typer.Option("--set", help="Override one protocol setting, key=value (repeatable), e.g. bo.n_max=3.")] = None,
    force: Annotated[bool, typer.Option(help="Write into a non-empty --out folder.")] = False,
    connect: Annotated[str | None, typer.Option(help="Zenoh endpoint of devices served by `auscultate devices`, e.g. tcp/127.0.0.1:7447.")] = None,
    tls: Annotated[Path | None, typer.Option(help=TLS_HELP)] = None,
    rerun: Annotated[str, typer.Option(help="Rerun view while the exam runs: spawn, connect, save (DIR/session.rrd) or none.")] = "save",
    fault: Annotated[list[str] | None, typer.Option(help="Inject a fault into the simulated devices, KIND@STATE (repeatable); see `auscultate faults`.")] = None,
    supervised: Annotated[bool, typer.Option("--supervised", help="Ask the operator (console) to accept each registration.")] = False,
    step: Annotated[bool, typer.Option("--step", help="Ask the operator to confirm every press.")] = False,
    auto: Annotated[bool, typer.Option("--auto", help="No confirmations (the default in simulation).")] = False,
    bmi: Annotated[float | None, typer.Option(help="BMI of the simulated patient (17-36; default: drawn from the seed).")] = None,
    clean_sources: Annotated[Path | None, typer.Option(help="Folder of real clean recordings the simulated stethoscope plays instead of its synthesizer.")] = None,
    quiet: Annotated[bool, typer.Option(help="No progress lines.")] = False,
    json_out: Annotated[bool, typer.Option("--json", help="Print summary.json to stdout at the end.")] = False,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Check a cell before it touches a person: every approach stops 5 cm off the skin at half speed; no press, no recording (logged as a dry run).")] = False,
    world: Annotated[str, typer.Option(help="Simulated cell: default (kinematic arm, one-axis press) or mujoco (arm dynamics and contact in MuJoCo, docs/mujoco.md).")] = "default",
) -> None:
    """Run a complete supervised-in-simulation exam: heart on the front, lungs front and back."""
    from auscultate.statemachine.config import load_config
    from auscultate.statemachine.runner import RunOptions, run_exam

    _check_seed(seed)
    _check_world(world, connect is not None)
    if rerun not in ("spawn", "connect", "save", "none"):
        fail(f"--rerun {rerun!r}: use spawn, connect, save or none")
    if tls is not None and connect is None:
        fail("--tls is for devices over Zenoh: give --connect tls/HOST:PORT too")
    if connect is not None:  # endpoint and certificates checked before anything is written
        from auscultate.adapters.zenoh.config import TlsSettings, ZenohConfigError, ZenohSettings

        try:
            ZenohSettings.of("client", connect=connect, tls=None if tls is None else TlsSettings(tls, "exam")).validate()
        except ZenohConfigError as e:
            fail(str(e))
    if sum([supervised, step, auto]) > 1:
        fail("choose one of --auto, --supervised, --step")
    if bmi is not None and not 15.0 <= bmi <= 40.0:
        fail(f"--bmi {bmi}: out of range; allowed [15, 40]")
    if fault:
        from auscultate.adapters.faults import parse_fault

        for f in fault:  # checked before anything is written
            parse_fault(f)
    overrides = list(set_ or [])
    if supervised:
        overrides.append("autonomy=supervised")
    elif step:
        overrides.append("autonomy=step")
    cfg = load_config(config, overrides)
    if clean_sources is not None:
        _check_clean_sources(clean_sources)
    _check_writable_dir(out_dir if out_dir is not None else Path("runs"), "--out")
    operator = None
    if cfg.autonomy != "auto" and connect is None and not sys.stdin.isatty():
        fail(f"autonomy {cfg.autonomy} needs an operator at a terminal (the console reads keys); "
             "run it in a terminal, or use --connect and supervise with `auscultate operator`")
    if cfg.autonomy != "auto" and connect is None:  # with --connect, `auscultate operator` supervises remotely
        from auscultate.adapters.console import ConsoleOperator

        operator = ConsoleOperator()
    opts = RunOptions(seed=seed, out=out_dir, force=force, connect=connect, tls=tls, rerun=rerun, faults=tuple(fault or ()),
                      bmi=bmi, clean_sources=clean_sources, progress=_progress_printer(quiet or json_out), operator=operator,
                      dry_run=dry_run, world=world)
    from auscultate.adapters.contracts import DeviceNotConnected

    try:
        res = run_exam(cfg, opts)
    except DeviceNotConnected as e:
        if connect is None:
            raise
        fail(f"cannot reach the devices at --connect {connect}: {e}; start them first "
             f"(`auscultate devices --sim --listen {connect}`) or check the endpoint")
    if json_out:
        print(json.dumps(res.summary, indent=2))
    else:
        out.print(summary_table(res.summary))
        err.print(f"total simulated exam time {res.summary['sim_time_s']:.0f} s, {res.summary['auscultations']} auscultations; "
                  f"log {res.log_path}" + (f", view {res.rrd_path}" if res.rrd_path else ""), highlight=False)
        if res.sink_error:
            err.print(f"[yellow]warning:[/] the Rerun view failed and was turned off: {res.sink_error}")
    if res.result.alarm:  # the abort could not confirm the stethoscope off the patient
        err.print(f"[bold red]exam aborted, {res.result.alarm}[/] (abort reason: {res.result.reason})", highlight=False)
    elif res.result.exit_code != 0:
        err.print(f"[bold yellow]exam aborted safely:[/] {res.result.reason}", highlight=False)
    raise typer.Exit(res.result.exit_code)


@app.command("config")
def config_cmd(
    config: Annotated[Path | None, typer.Option(help="Check this TOML file and print it with defaults filled in.")] = None,
    set_: Annotated[list[str] | None, typer.Option("--set", help="Override key=value (repeatable).")] = None,
) -> None:
    """Print the exam protocol (every number of the paper as a default) as TOML."""
    from auscultate.statemachine.config import load_config, to_toml

    print(to_toml(load_config(config, list(set_ or []))), end="")


@app.command()
def replay(
    logs: Annotated[list[str], typer.Argument(help="Session logs: DIR/session.mcap files, folders (searched for *.mcap) or glob patterns.", show_default=False, metavar="PATH")],
    all_: Annotated[bool, typer.Option("--all", help="List every divergence, not only the first.")] = False,
    json_out: Annotated[bool, typer.Option("--json", help="Machine-readable report (for many logs: one JSON line per log).")] = False,
    config: Annotated[Path | None, typer.Option(help="Replay the logged inputs under another protocol (TOML).")] = None,
    set_: Annotated[list[str] | None, typer.Option("--set", help="Change one protocol setting for the replay, key=value.")] = None,
    tolerance: Annotated[
        float,
        typer.Option(help="Relative tolerance for floats (CPUs round vector math differently in the last bit); 0: byte for byte."),
    ] = 1e-9,
    workers: Annotated[int | None, typer.Option(help="Replay on a local Dask cluster of N worker processes (needs the extra auscultate\\[fleet]).")] = None,
    scheduler: Annotated[str | None, typer.Option(help="Replay on an existing Dask cluster, e.g. tcp://127.0.0.1:8786 (its workers must see the logs).")] = None,
    cache: Annotated[Path | None, typer.Option(help="Reuse registrations and quality scores derived before from the same input by the same code and libraries, kept in this folder (docs/replay.md); everything else is re-derived.")] = None,
) -> None:
    """Re-run the exam code on the logged inputs and compare every decision with the log.

    One log: its report (exit 0 identical, 1 diverged). Many logs (several paths, a folder, a glob, or --workers/--scheduler): a progress line per finished log on stderr, then a table (or --json lines); exit 1 if any log diverged or could not be replayed."""
    from auscultate.replay.replayer import format_report, replay_log

    single = (len(logs) == 1 and workers is None and scheduler is None and not Path(logs[0]).is_dir()
              and not set("*?[") & set(logs[0]))
    if not single:
        raise typer.Exit(_replay_library(logs, all_, json_out, config, list(set_ or []), tolerance, workers, scheduler, cache))
    rep = replay_log(Path(logs[0]), config=config, overrides=list(set_ or []), stop_at_first=not all_, tolerance=tolerance,
                     cache=_replay_cache(cache))
    if json_out:
        print(json.dumps(rep.to_dict(), indent=2))
    else:
        print(format_report(rep, all_=all_))
    raise typer.Exit(0 if rep.identical and not rep.damaged else 1)


def _replay_cache(cache: Path | None) -> Any:
    if cache is None:
        return None
    from auscultate.replay.memo import DerivationCache

    try:
        return DerivationCache(cache)
    except OSError as e:
        fail(f"--cache {cache}: cannot use it as a cache folder ({e.strerror or e}); pass a folder you can write")


def _replay_library(logs: list[str], all_: bool, json_out: bool, config: Path | None, overrides: list[str],
                    tolerance: float, workers: int | None, scheduler: str | None, cache: Path | None = None) -> int:
    from auscultate.replay import fleet
    from auscultate.replay.cluster import ClusterError, check_options, client_for
    from auscultate.statemachine.config import load_config

    try:
        check_options(workers, scheduler)
        paths = fleet.expand_paths(logs)
    except (ClusterError, fleet.FleetInputError) as e:
        fail(str(e))
    if not 0.0 <= tolerance < 1e-3:
        fail(f"--tolerance {tolerance}: tolerance must be a relative float tolerance in [0, 1e-3); 0 compares byte for byte")
    load_config(config, overrides)  # a bad --config/--set is one error for all logs, before any replay
    if cache is not None:
        _replay_cache(cache)  # a folder that cannot be one is one error, before any replay
    opts = fleet.ReplayOptions(str(config) if config else None, tuple(overrides), tolerance, all_,
                               str(cache.resolve()) if cache is not None else None)
    results: list[Any] = []
    c = dict.fromkeys(fleet.STATUSES, 0)
    try:
        with client_for(workers, scheduler) as client:
            where = ("in process" if client is None else
                     f"on {len(client.scheduler_info().get('workers', {}))} Dask workers ({scheduler or 'local cluster'})")
            err.print(f"replaying {len(paths)} logs {where}", highlight=False)
            for res in fleet.run(paths, opts, client):
                results.append(res)
                c[res.status] += 1
                err.print(escape(fleet.progress_line(len(results), len(paths), c, res)), highlight=False, soft_wrap=True)
                if json_out:
                    print(json.dumps(res.to_dict(), sort_keys=True), flush=True)
    except ClusterError as e:
        fail(str(e))
    if not json_out:
        out.print(_fleet_table(results, c))
    return 0 if all(r.ok for r in results) and len(results) == len(paths) else 1


def _fleet_table(results: list[Any], c: dict[str, int]) -> Any:
    from rich.console import Group

    from auscultate.replay import fleet

    t = Table(title=f"Replay of {len(results)} logs", box=None, pad_edge=False)
    t.add_column("result")
    t.add_column("logs", justify="right")
    for s in fleet.STATUSES:
        if c[s] or s != "failed":
            t.add_row(fleet.LABELS[s], str(c[s]))
    bad = sorted((r for r in results if not r.ok), key=lambda r: r.log)
    if not bad:
        return t
    d = Table(box=None, pad_edge=False, title="Not identical")
    for col in ("log", "result", "first divergence / why"):
        d.add_column(col, overflow="fold")
    for r in bad:
        why = r.detail
        if r.status == "diverged" and r.first_divergence:
            fd = r.first_divergence
            why = f"{r.detail}: logged {fd['logged']} | new {fd['new']}"
        d.add_row(escape(r.log), fleet.LABELS[r.status], escape(why))
    return Group(t, d)


@app.command()
def sessions(
    folder: Annotated[Path, typer.Argument(help="A library of session logs (searched for *.mcap, recursively).")],
    json_out: Annotated[bool, typer.Option("--json", help="One JSON line per session.")] = False,
) -> None:
    """The library's index: one line per session log (id, start in UTC, patient, outcome, exam time, auscultations, lowest best quality), read from each log's summary and last records. A log without a recorded start (an older log) shows the time its file was written, marked (file)."""
    from auscultate.replay.sessions import find_logs, read_entry

    if not folder.is_dir():
        fail(f"{folder}: not a folder; give the folder that holds the session logs" if folder.exists()
             else f"{folder} does not exist; give the folder that holds the session logs")
    logs = find_logs(folder)
    if not logs:
        fail(f"{folder}: the folder holds no .mcap log")
    cols = ("session", "start_utc", "patient", "outcome", "exam_s", "auscultations", "lowest_best_q", "log")
    if not json_out:
        print("\t".join(cols))
    for p in logs:  # one line per session as it is read (a plain, tab-separated line: for grep, cut, awk)
        e = read_entry(p)
        if json_out:
            print(json.dumps(e.to_dict(), sort_keys=True))
            continue
        outcome = e.outcome + (f" ({e.note})" if e.note else "") + (f": {e.reason}" if e.reason else "")
        start = e.started or (f"{e.written} (file)" if e.written else "-")
        print("\t".join((e.session_id or "-", start, e.patient or "-", outcome,
                         "-" if e.duration_s is None else f"{e.duration_s:.1f}",
                         "-" if e.auscultations is None else str(e.auscultations),
                         "-" if e.lowest_best_quality is None else f"{e.lowest_best_quality:.3f}", e.log)))


@app.command()
def view(
    log: Annotated[Path, typer.Argument(help="DIR/session.mcap of a past exam.")],
    save: Annotated[Path | None, typer.Option(help="Write the Rerun recording to this .rrd file instead of opening the viewer.")] = None,
) -> None:
    """Build the Rerun recording of a session from its log (MCAP is the record; .rrd is a view)."""
    from auscultate.logs.mcap_log import ReadReport, read_log
    from auscultate.logs.rerun_view import build_recording

    if save is not None:
        _check_writable_file(save, "--save")
    rep = ReadReport(log)
    events = read_log(log, rep)
    if not events:
        fail(f"{log} holds no events, nothing to view" + (f" ({rep.note})" if rep.recovered else ""))
    if rep.note:
        err.print(f"[yellow]note:[/] {escape(rep.note)}")
    from auscultate.logs.rerun_view import RerunSinkError

    try:
        summary = build_recording(
            events, save=save, spawn=save is None, start_utc=rep.metadata.get("session", {}).get("start_utc")
        )
    except RerunSinkError as e:
        fail(f"{e} (on a machine without a display, use --save FILE.rrd)")
    if save is not None:
        err.print(f"wrote {save} ({len(events)} events)")
    _ = summary


@app.command()
def info(
    log: Annotated[Path, typer.Argument(help="A session.mcap.")],
    verify: Annotated[bool, typer.Option("--verify", help="Check the log's integrity: every CRC and the audit chain; "
                                         "say intact (exit 0), or what is damaged and where the chain breaks (exit 1).")] = False,
) -> None:
    """Summarize a session log: metadata, channels, events, outcome, integrity."""
    from auscultate.logs.mcap_log import ReadReport, read_log
    from auscultate.statemachine.state import FoldError, fold

    rep = ReadReport(log)
    events = read_log(log, rep)
    if not events:
        fail(f"{log} holds no events: not a session log, or cut short before its first event"
             + (f" ({rep.note})" if rep.note else ""))
    if verify:
        lines = [f"damaged: {d}" for d in rep.damage]
        if rep.recovered:
            lines.append(f"cut short: {rep.note.split(';')[0]}")
        lines.append(f"chain: {rep.chain}")
        ok = rep.chain_status == "intact" and not rep.damage and not rep.recovered
        print(("intact: " if ok else "NOT intact: ") + f"{log} ({len(events)} events)")
        print("\n".join("  " + ln for ln in lines))
        raise typer.Exit(0 if ok else 1)
    try:
        st = fold(events)
        state: dict[str, Any] = {"session_id": st.session_id, "state": st.state, "done": st.done, "aborted": st.aborted,
                                 "abort_reason": st.abort_reason, "auscultations": st.auscultations, "sim_time_s": st.t_ns / 1e9}
    except FoldError as e:  # events are missing (a corrupt chunk): the state is that of the part before the gap
        st = fold(events[: next((i for i, ev in enumerate(events) if ev.seq != i + 1), 0)])
        state = {"session_id": st.session_id, "state": st.state, "done": st.done, "aborted": st.aborted,
                 "abort_reason": st.abort_reason, "auscultations": st.auscultations, "sim_time_s": st.t_ns / 1e9,
                 "state_note": f"folded up to seq {st.last_seq} only: {e}"}
    print(json.dumps({
        "events": len(events), "recovered": rep.recovered, "note": rep.note, **state,
        "damage": rep.damage, "chain": rep.chain_status, "chain_detail": rep.chain,
        "metadata": {k: v for k, v in rep.metadata.items() if k != "protocol"},
    }, indent=2))


@app.command()
def report(
    log: Annotated[Path, typer.Argument(help="DIR/session.mcap of a past exam.")],
    out_file: Annotated[Path | None, typer.Option("--out", help="The HTML file to write (default: report.html beside the log).")] = None,
) -> None:
    """Write the clinician's report of a session: one self-contained HTML page (offline, no server)."""
    from auscultate.replay.report import write_report

    dest = out_file if out_file is not None else log.with_name("report.html")
    _check_writable_file(dest, "--out")
    path, rep = write_report(log, dest)
    if rep.note:
        err.print(f"[yellow]note:[/] {escape(rep.note)}")
    err.print(f"wrote {path} ({rep.outcome}, {len(rep.regions)} regions, {rep.auscultations} recordings)", highlight=False)


@app.command()
def recover(
    log: Annotated[Path, typer.Argument(help="A session.mcap cut short or damaged.")],
    out_: Annotated[Path, typer.Argument(metavar="OUT", help="Where to write the recovered, indexed MCAP.")],
) -> None:
    """Write every record that can be read from a cut or damaged log (the messages of a torn last chunk
    included) into a new, valid, indexed MCAP; the audit chain's links are kept as they were."""
    from auscultate.logs.integrity import IntegrityError
    from auscultate.logs.integrity import recover as recover_log

    if out_.resolve() == log.resolve():
        fail(f"OUT {out_} is the input log; give another file name (the input is never changed)")
    _check_writable_file(out_, "OUT")
    try:
        sc = recover_log(log, out_)
    except IntegrityError as e:
        fail(str(e))
    n = sum(1 for msg in sc.messages if msg.topic.startswith(("/input/", "/decision/", "/request/")))
    what = "cut short" if sc.cut_short else ("damaged" if sc.damage else "intact")
    err.print(escape(f"wrote {out_}: {len(sc.messages)} messages ({n} events, {sc.torn_messages} from a torn last chunk), "
                     f"{len(sc.metadata)} metadata records; the input was {what}"), highlight=False, soft_wrap=True)
    for d in sc.damage:
        err.print(escape(f"  {d.describe()}"), highlight=False, soft_wrap=True)


@app.command()
def faults() -> None:
    """List the fault kinds that `auscultate exam --fault KIND@STATE` can inject, and what the exam does."""
    from auscultate.adapters.faults import FAULT_KINDS, FAULT_STATES

    t = Table(title="Injectable faults (KIND@STATE[:COUNT]; @Abort hits the abort itself, with a fault that starts it)")
    t.add_column("kind")
    t.add_column("states")
    t.add_column("what happens")
    for k, v in FAULT_KINDS.items():
        t.add_row(k, ", ".join(FAULT_STATES[k]), v)
    out.print(t)


@app.command(context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
def bench(
    ctx: typer.Context,
    name: Annotated[str, typer.Argument(help="all, or one of: registration, table1, exam, estimators, devices, log, bo_step, view, replay, abort")],
    markdown: Annotated[Path | None, typer.Option("--markdown", help="Also write the table into this Markdown file (its section for the benchmark, with date, machine and command), e.g. docs/measured.md.")] = None,
) -> None:
    """Run a benchmark (prints a table with ratios against a baseline measured in the same run).

    `all` runs every benchmark with the arguments behind the documented figures."""
    import datetime

    from auscultate import benchmarks

    if name == "all" and ctx.args:
        fail("bench all takes no benchmark arguments; run one benchmark to pass its own")
    runs = list(benchmarks.ALL.items()) if name == "all" else [(name, list(ctx.args))]
    for bench_name, _ in runs:
        try:
            benchmarks.load(bench_name)
        except KeyError:
            fail(f"no benchmark named {bench_name!r}; known: all, {', '.join(benchmarks.known())}")
    if markdown is not None and markdown.is_dir():
        fail(f"--markdown {markdown}: is a folder; give a Markdown file such as docs/measured.md")
    import argparse
    import contextlib

    @contextlib.contextmanager
    def one_line_usage(bench_name: str) -> Any:  # argparse's usage + exit(2) becomes one error line
        def error(parser: argparse.ArgumentParser, message: str) -> Any:
            raise _OptionError(f"bench {bench_name}: {message}", "auscultate bench")

        plain_error = argparse.ArgumentParser.error
        setattr(argparse.ArgumentParser, "error", error)  # noqa: B010 - patched for this call only
        try:
            yield
        finally:
            setattr(argparse.ArgumentParser, "error", plain_error)  # noqa: B010

    worst = 0
    for bench_name, argv in runs:
        if markdown is None:
            with one_line_usage(bench_name):
                worst = max(worst, int(benchmarks.load(bench_name).main(argv) or 0))
            continue
        where = benchmarks.machine()  # read before the run: the load average at its start
        with one_line_usage(bench_name):
            rc, text = benchmarks.run_captured(bench_name, argv)
        worst = max(worst, rc)
        # the date of a benchmark run is a fact about the measurement, not an input of the exam
        when = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
        section = benchmarks.markdown_section(bench_name, argv, text, when, where)
        try:
            benchmarks.update_markdown(str(markdown), bench_name, section)
        except OSError as e:
            fail(f"--markdown {markdown}: cannot write it ({e.strerror or e})")
        err.print(f"{bench_name}: written into {markdown}")
    raise typer.Exit(worst)


@app.command()
def devices(
    sim: Annotated[bool, typer.Option("--sim", help="Serve the simulated patient, arm, camera and stethoscope.")] = False,
    listen: Annotated[str, typer.Option(help="Zenoh endpoint to listen on (loopback, or tls/HOST:PORT with --tls).")] = "tcp/127.0.0.1:7447",
    seed: Annotated[int, typer.Option(help="Seed of the simulated patient.")] = 0,
    cell: Annotated[str | None, typer.Option(help="Cell name in the key expressions auscultation/<cell>/... (default: the --tls folder's, else sim).")] = None,
    bmi: Annotated[float | None, typer.Option(help="BMI of the simulated patient.")] = None,
    sample_rate: Annotated[int, typer.Option(help="Stethoscope sample rate (Hz).")] = 4000,
    clean_sources: Annotated[Path | None, typer.Option(help="Folder of real clean recordings to play instead of the synthesizer.")] = None,
    tls: Annotated[Path | None, typer.Option(help=TLS_HELP)] = None,
    allow_remote: Annotated[bool, typer.Option(hidden=True, help="Obsolete: a non-loopback endpoint needs --tls.")] = False,
    cell_file: Annotated[Path | None, typer.Option(help="A real cell's TOML file (docs/real-cell.md): the UR arm, RealSense camera and audio stethoscope it names are served, the others simulated.")] = None,
    arm: Annotated[str | None, typer.Option(help="Without a cell file: sim or ur:HOST (the others stay simulated).")] = None,
    camera: Annotated[str | None, typer.Option(help="Without a cell file: sim, realsense[:SERIAL] or realsense-software.")] = None,
    stethoscope: Annotated[str | None, typer.Option(help="Without a cell file: sim, audio:NAME (or index) or audio-loopback.")] = None,
    world: Annotated[str, typer.Option(help="Simulated cell with --sim: default or mujoco (docs/mujoco.md).")] = "default",
) -> None:
    """Serve devices over Zenoh (queryables, state stream, liveliness) until interrupted."""
    from auscultate.adapters.zenoh.cli import devices_command

    named = any(v is not None for v in (arm, camera, stethoscope))
    if not sim and cell_file is None and not named:
        fail("give --sim (the simulated cell) or --cell-file CELL.toml (a real cell, see docs/real-cell.md)")
    if sim and (cell_file is not None or named):
        fail("--sim and --cell-file/--arm/--camera/--stethoscope exclude each other: the devices named are served, the others simulated")
    _check_world(world, False)
    if world != "default" and not sim:
        fail(f"--world {world} is for --sim: a cell file or --arm/--camera/--stethoscope serve their own devices")
    raise typer.Exit(devices_command(sim=sim, listen=listen, seed=seed, cell=cell, bmi=bmi, sample_rate=sample_rate,
                                     clean_sources=clean_sources, allow_remote=allow_remote, tls=tls,
                                     cell_file=cell_file, drivers={"arm": arm, "camera": camera, "stethoscope": stethoscope},
                                     world=world))


@app.command()
def operator(
    action: Annotated[str, typer.Argument(help="abort, accept, reject, pause, resume, confirm or skip")] = "abort",
    connect: Annotated[str, typer.Option(help="Zenoh endpoint of the cell (the `auscultate devices` router).")] = "tcp/127.0.0.1:7447",
    side: Annotated[str, typer.Option(help="Side whose registration is accepted/rejected.")] = "front",
    reason: Annotated[str, typer.Option(help="Why (recorded in the log) for abort.")] = "operator abort",
    cell: Annotated[str | None, typer.Option(help="Cell name in the key expressions (default: the --tls folder's, else sim).")] = None,
    tls: Annotated[Path | None, typer.Option(help=TLS_HELP)] = None,
) -> None:
    """Send one operator input to a running exam over Zenoh (supervise from another machine)."""
    from auscultate.adapters.zenoh.cli import operator_command

    raise typer.Exit(operator_command(action=action, connect=connect, side=side, reason=reason, cell=cell, tls=tls))


@app.command()
def abort(
    connect: Annotated[str, typer.Option(help="Zenoh endpoint of the cell, e.g. tcp/127.0.0.1:7447.")] = "tcp/127.0.0.1:7447",
    reason: Annotated[str, typer.Option(help="Why (recorded in the log).")] = "operator abort",
    cell: Annotated[str | None, typer.Option(help="Cell name in the key expressions (default: the --tls folder's, else sim).")] = None,
    tls: Annotated[Path | None, typer.Option(help=TLS_HELP)] = None,
) -> None:
    """Abort a running exam over Zenoh (it stops, retracts, goes home and logs the reason)."""
    from auscultate.adapters.zenoh.cli import abort_command

    raise typer.Exit(abort_command(connect=connect, reason=reason, cell=cell, tls=tls))


cell_app = typer.Typer(help="A cell's Zenoh security: certificates and access list (docs/deployment.md).", no_args_is_help=True)
app.add_typer(cell_app, name="cell")


@cell_app.command("init")
def cell_init(
    directory: Annotated[Path, typer.Argument(help="Folder to write (must be empty unless --force).")],
    cell: Annotated[str, typer.Option(help="Cell name: letters, digits, '-', '_' (keys auscultation/<cell>/...).")],
    host: Annotated[list[str] | None, typer.Option(help="Name or IP the exam and operators use to reach the device host (repeatable; localhost and 127.0.0.1 are always in).")] = None,
    days: Annotated[int, typer.Option(help="Validity of the certificates in days.")] = 30,
    force: Annotated[bool, typer.Option(help="Overwrite the cell files in a non-empty DIR.")] = False,
) -> None:
    """Write a TEST PKI (CA, device, exam and operator certificates) and the cell's access list into DIR."""
    from auscultate.adapters.zenoh.secure import SecureConfigError, init_cell

    try:
        files = init_cell(directory, cell, host or (), days=days, force=force)
    except SecureConfigError as e:
        fail(str(e))
    from auscultate.adapters.cellfile import cell_file_template

    cell_toml = Path(directory) / "cell.toml"  # a cell file to start from (docs/hardware.md)
    try:
        cell_toml.write_text(cell_file_template(cell))
        files = {**files, "cell_file": cell_toml}
    except OSError as e:
        fail(f"cannot write {cell_toml}: {e.strerror or e}")
    err.print(f"wrote cell {cell} into {directory}: {', '.join(sorted(p.name for p in files.values()))}; "
              f"ca.key can issue certificates for this cell: keep it off the cell's computers", highlight=False, soft_wrap=True)


def _mount() -> None:
    for mod, attr, name in (("auscultate.estimators.cli", "app", "estimators"),):
        try:
            app.add_typer(getattr(importlib.import_module(mod), attr), name=name)
        except (ImportError, AttributeError):
            pass
    for mod, attr, name in (("auscultate.planning.reg_cli", "register_command", "register"),):
        try:
            app.command(name)(getattr(importlib.import_module(mod), attr))
        except (ImportError, AttributeError):
            pass


_mount()


def _click_errors() -> tuple[type[Exception], ...]:
    """Click's usage-error class: typer >= 0.2x vendors click as ``typer._click`` and raises its own
    ``ClickException``, older typer raises click's; both are caught."""
    out: list[type[Exception]] = []
    for mod in ("typer._click.exceptions", "click.exceptions"):
        try:
            out.append(importlib.import_module(mod).ClickException)
        except (ImportError, AttributeError):
            pass
    return tuple(out)


class _OptionError(Exception):
    """A converted option value that no command accepts (NaN, inf, an integer beyond INT_LIMIT)."""

    def __init__(self, msg: str, command_path: str) -> None:
        super().__init__(msg)
        self.command_path = command_path


def _bad_number(v: Any) -> str | None:
    if isinstance(v, float) and not math.isfinite(v):
        return f"{v} is not a finite number"
    if isinstance(v, int) and not isinstance(v, bool) and abs(v) > INT_LIMIT:
        shown = v if v.bit_length() <= 80 else f"an integer of {len(str(abs(v)))} digits"
        return f"{shown} is too large (at most {INT_LIMIT})"
    return None


def _guard_numbers(command: Any, path: str) -> None:
    """Wrap the callback of every (sub)command of the click tree so that a NaN, an infinity or a huge integer
    given to *any* numeric option or argument is refused before the command runs; a subcommand added later
    is covered without being listed here."""
    subs = getattr(command, "commands", None)
    if isinstance(subs, dict):
        for name, sub in subs.items():
            _guard_numbers(sub, f"{path} {name}")
    callback = getattr(command, "callback", None)
    if callback is None or getattr(callback, "_numbers_guarded", False):
        return
    names = {p.name: (p.opts[0] if getattr(p, "opts", None) and p.opts[0].startswith("-") else (p.name or "").upper())
             for p in command.params}

    def guarded(*args: Any, **kwargs: Any) -> Any:
        for k, v in kwargs.items():
            for item in v if isinstance(v, (list, tuple)) else (v,):
                why = _bad_number(item)
                if why is not None:
                    raise _OptionError(f"{names.get(k, k)}: {why}", path)
        return callback(*args, **kwargs)

    guarded._numbers_guarded = True  # type: ignore[attr-defined]
    command.callback = guarded


def _usage_line(e: Exception) -> str:
    """Click's usage error (unknown option, missing argument, bad value) as one line with a hint."""
    fmt: Callable[[], str] = getattr(e, "format_message", lambda: str(e))
    msg = _one_line(fmt())
    msg = msg[:1].lower() + msg[1:]
    ctx = getattr(e, "ctx", None)
    cmd = ctx.command_path if ctx is not None else "auscultate"
    return f"{msg} (see {cmd} --help)"


def _os_line(e: OSError) -> str:
    return f"{e.filename}: {e.strerror}" if e.filename and e.strerror else _one_line(e)


@functools.cache
def _command() -> Any:
    """The click command tree of ``app`` with the number guard (built once per process)."""
    command = typer.main.get_command(app)
    _guard_numbers(command, "auscultate")
    return command


def main(argv: list[str] | None = None) -> None:
    """The ``auscultate`` console script; ``argv`` (default ``sys.argv[1:]``) lets tests run it in process."""
    args = sys.argv[1:] if argv is None else list(argv)
    errors = _user_errors()
    command = _command()
    try:
        rc = command.main(args=args, prog_name="auscultate", standalone_mode=False)  # returns a typer.Exit's code
    except typer.Exit as e:
        sys.exit(e.exit_code)
    except (typer.Abort, KeyboardInterrupt):
        err.print("interrupted")
        sys.exit(130)
    except _OptionError as e:
        _error_line(f"{e} (see {e.command_path} --help)")
        sys.exit(EXIT_USAGE)
    except errors as e:
        _error_line(_os_line(e) if isinstance(e, OSError) else e)
        sys.exit(EXIT_USAGE)
    except (IsADirectoryError, NotADirectoryError, PermissionError) as e:  # a path given where it cannot be used
        _error_line(_os_line(e))
        sys.exit(EXIT_USAGE)
    except ConnectionError as e:  # a zenoh endpoint that cannot be listened on or reached
        _error_line(e)
        sys.exit(EXIT_USAGE)
    except Exception as e:  # click usage errors (an unknown option, a missing argument, a bad value)
        if not isinstance(e, _click_errors()):
            raise
        if type(e).__name__ == "NoArgsIsHelpError":  # a bare group (`auscultate`): its help, as before
            e.show()  # type: ignore[attr-defined]
        else:
            _error_line(_usage_line(e))
        sys.exit(EXIT_USAGE)
    sys.exit(rc if isinstance(rc, int) else 0)


if __name__ == "__main__":
    main()
