"""``auscultate``: the command line of the robotic auscultation exam.

Every user mistake (missing file, bad value, non-empty output folder, a file that is not a log)
prints one line, ``error: ...``, and exits with code 2; an aborted exam exits 3; a done exam 0.
"""

from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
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
        ("auscultate.planning.registration", "RegistrationInputError"),
        ("auscultate.estimators.core", "AudioError"),
        ("auscultate.estimators.core", "ModelError"),
    ):
        try:
            errs.append(getattr(importlib.import_module(mod), name))
        except (ImportError, AttributeError):
            pass
    return tuple(errs)


def fail(msg: str, code: int = EXIT_USAGE) -> None:
    err.print(f"[bold red]error:[/] {msg}", highlight=False, soft_wrap=True)
    raise typer.Exit(code)


# ------------------------------------------------------------------------------------------ exam
def _progress_printer(quiet: bool) -> Any:
    from auscultate.logs import messages as m

    def show(ev: Any) -> None:
        if quiet:
            return
        p = ev.payload
        t = ev.t_ns / 1e9
        if isinstance(p, m.Transition) and p.dest in ("Scan", "Register", "Review", "Plan", "Done", "Abort"):
            err.print(f"[dim]{t:7.1f} s[/]  [cyan]{p.dest:<8}[/] {p.phase}", highlight=False)
        elif isinstance(p, m.Registration):
            err.print(f"[dim]{t:7.1f} s[/]  registration {p.side}: fitness {p.fitness:.2f}, residual "
                      f"{p.residual_m * 1000:.1f} mm, [bold]{p.verdict}[/] ({p.reference})", highlight=False)
        elif isinstance(p, m.QualityEstimated):
            err.print(f"[dim]{t:7.1f} s[/]  {p.structure:<5} {p.region:<20} attempt {p.attempt}: quality "
                      f"[bold]{p.quality:.2f}[/]{' ' + ','.join(p.flags) if p.flags else ''}", highlight=False)
        elif isinstance(p, m.RegionDone):
            bq = "-" if p.best_quality is None else f"{p.best_quality:.2f}"
            err.print(f"[dim]{t:7.1f} s[/]  [green]region done[/] {p.region} ({p.reason}), best {bq}", highlight=False)
        elif isinstance(p, (m.DeviceFault, m.SafetyAction)) or (isinstance(p, m.Note) and p.level in ("warning", "error")):
            err.print(f"[dim]{t:7.1f} s[/]  [yellow]{p.TYPE}[/] {getattr(p, 'detail', '') or getattr(p, 'text', '')}", highlight=False)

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
) -> None:
    """Run a complete supervised-in-simulation exam: heart on the front, lungs front and back."""
    from auscultate.statemachine.config import load_config
    from auscultate.statemachine.runner import RunOptions, run_exam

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
    operator = None
    if cfg.autonomy != "auto" and connect is None and not sys.stdin.isatty():
        fail(f"autonomy {cfg.autonomy} needs an operator at a terminal (the console reads keys); "
             "run it in a terminal, or use --connect and supervise with `auscultate operator`")
    if cfg.autonomy != "auto" and connect is None:  # with --connect, `auscultate operator` supervises remotely
        from auscultate.adapters.console import ConsoleOperator

        operator = ConsoleOperator()
    opts = RunOptions(seed=seed, out=out_dir, force=force, connect=connect, tls=tls, rerun=rerun, faults=tuple(fault or ()),
                      bmi=bmi, clean_sources=clean_sources, progress=_progress_printer(quiet or json_out), operator=operator)
    res = run_exam(cfg, opts)
    if json_out:
        print(json.dumps(res.summary, indent=2))
    else:
        out.print(summary_table(res.summary))
        err.print(f"total simulated exam time {res.summary['sim_time_s']:.0f} s, {res.summary['auscultations']} auscultations; "
                  f"log {res.log_path}" + (f", view {res.rrd_path}" if res.rrd_path else ""), highlight=False)
        if res.sink_error:
            err.print(f"[yellow]warning:[/] the Rerun view failed and was turned off: {res.sink_error}")
    if res.result.exit_code != 0:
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
    log: Annotated[Path, typer.Argument(help="DIR/session.mcap of a past exam.")],
    all_: Annotated[bool, typer.Option("--all", help="List every divergence, not only the first.")] = False,
    json_out: Annotated[bool, typer.Option("--json", help="Machine-readable report.")] = False,
    config: Annotated[Path | None, typer.Option(help="Replay the logged inputs under another protocol (TOML).")] = None,
    set_: Annotated[list[str] | None, typer.Option("--set", help="Change one protocol setting for the replay, key=value.")] = None,
    tolerance: Annotated[
        float,
        typer.Option(help="Relative tolerance for floats (CPUs round vector math differently in the last bit); 0: byte for byte."),
    ] = 1e-9,
) -> None:
    """Re-run the exam code on the logged inputs and compare every decision with the log."""
    from auscultate.replay.replayer import format_report, replay_log

    rep = replay_log(log, config=config, overrides=list(set_ or []), stop_at_first=not all_, tolerance=tolerance)
    if json_out:
        print(json.dumps(rep.to_dict(), indent=2))
    else:
        print(format_report(rep, all_=all_))
    raise typer.Exit(0 if rep.identical else 1)


@app.command()
def view(
    log: Annotated[Path, typer.Argument(help="DIR/session.mcap of a past exam.")],
    save: Annotated[Path | None, typer.Option(help="Write the Rerun recording to this .rrd file instead of opening the viewer.")] = None,
) -> None:
    """Build the Rerun recording of a session from its log (MCAP is the record; .rrd is a view)."""
    from auscultate.logs.mcap_log import ReadReport, read_log
    from auscultate.logs.rerun_sink import build_recording

    rep = ReadReport(log)
    events = read_log(log, rep)
    if rep.recovered:
        err.print(f"[yellow]note:[/] {rep.note}")
    from auscultate.logs.rerun_sink import RerunSinkError

    try:
        summary = build_recording(events, save=save, spawn=save is None)
    except RerunSinkError as e:
        fail(f"{e} (on a machine without a display, use --save FILE.rrd)")
    if save is not None:
        err.print(f"wrote {save} ({len(events)} events)")
    _ = summary


@app.command()
def info(log: Annotated[Path, typer.Argument(help="A session.mcap.")]) -> None:
    """Summarize a session log: metadata, channels, events, outcome."""
    from auscultate.logs.mcap_log import ReadReport, read_log
    from auscultate.statemachine.state import fold

    rep = ReadReport(log)
    events = read_log(log, rep)
    st = fold(events)
    print(json.dumps({
        "events": len(events), "recovered": rep.recovered, "note": rep.note,
        "session_id": st.session_id, "state": st.state, "done": st.done, "aborted": st.aborted,
        "abort_reason": st.abort_reason, "auscultations": st.auscultations, "sim_time_s": st.t_ns / 1e9,
        "metadata": {k: v for k, v in rep.metadata.items() if k != "protocol"},
    }, indent=2))


@app.command()
def faults() -> None:
    """List the fault kinds that `auscultate exam --fault KIND@STATE` can inject, and what the exam does."""
    from auscultate.adapters.faults import FAULT_KINDS

    t = Table(title="Injectable faults (KIND@STATE)")
    t.add_column("kind")
    t.add_column("what happens")
    for k, v in FAULT_KINDS.items():
        t.add_row(k, v)
    out.print(t)


@app.command(context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
def bench(
    ctx: typer.Context,
    name: Annotated[str, typer.Argument(help="registration, table1, exam, estimators, devices, log, bo_step, view, replay, abort")],
) -> None:
    """Run a benchmark (prints a table with ratios against a baseline measured in the same run)."""
    from auscultate import benchmarks

    try:
        mod = benchmarks.load(name)
    except KeyError:
        fail(f"no benchmark named {name!r}; known: {', '.join(benchmarks.known())}")
    raise typer.Exit(int(mod.main(list(ctx.args)) or 0))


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
) -> None:
    """Serve devices over Zenoh (queryables, state stream, liveliness) until interrupted."""
    from auscultate.adapters.zenoh.cli import devices_command

    if not sim:
        fail("only simulated devices can be served here: pass --sim")
    raise typer.Exit(devices_command(sim=True, listen=listen, seed=seed, cell=cell, bmi=bmi, sample_rate=sample_rate,
                                     clean_sources=clean_sources, allow_remote=allow_remote, tls=tls))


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


def main() -> None:
    errors = _user_errors()
    try:
        rc = app(standalone_mode=False)  # click returns the code of a typer.Exit here
    except typer.Exit as e:
        sys.exit(e.exit_code)
    except (typer.Abort, KeyboardInterrupt):
        err.print("interrupted")
        sys.exit(130)
    except errors as e:
        err.print(f"[bold red]error:[/] {e}", highlight=False, soft_wrap=True)
        sys.exit(EXIT_USAGE)
    except Exception as e:  # click usage errors (an unknown option, a bad value)
        if isinstance(e, _click_errors()):
            e.show()  # type: ignore[attr-defined]
            sys.exit(EXIT_USAGE)
        raise
    sys.exit(rc if isinstance(rc, int) else 0)


if __name__ == "__main__":
    main()
