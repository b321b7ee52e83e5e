"""Bad input to every subcommand (issue #24): one line on stderr, ``error: ...`` (or the documented refusal
``X not delivered: ...`` of ``operator``/``abort``), a non-zero exit, never a traceback, never accepted.

The CLI runs in process through :func:`auscultate.cli.main`. Whatever would run for long once accepted (an
exam, a device server, TPOT, a registration, a Rerun recording) is replaced by a sentinel that raises
``Accepted``: a bad value that slipped past validation fails its case at once instead of running. The
numeric sweep lists the subcommands and their options from the typer app, so a new subcommand or option is
swept without being named here (only its required arguments must be given in ``REQUIRED``).
"""

from __future__ import annotations

import inspect
import os
import shutil
import subprocess
import sys
import typing
from pathlib import Path

import pytest
import typer

from auscultate import cli
from auscultate.statemachine.config import ExamConfig

ROOT = Path(__file__).resolve().parents[1]
FIXTURE = ROOT / "tests" / "fixtures" / "heart-abort-s3" / "session.mcap"
SHORT = ["--set", "phases=front:heart", "--set", "recording.seconds=2", "--set", "bo.n_max=1", "--rerun", "none"]
REFUSAL = ("error:", "abort not delivered:", "pause not delivered:")


class Accepted(Exception):
    """A bad input reached the long-running part of a command."""


def _accepted(*_a: object, **_k: object) -> None:
    raise Accepted("a bad input was accepted and the command started its work")


@pytest.fixture
def no_long_runs(monkeypatch):
    import open3d as o3d

    import auscultate.adapters.zenoh.cli as zcli
    import auscultate.estimators.nested as nested
    import auscultate.estimators.train as train
    import auscultate.logs.rerun_view as rerun_view
    import auscultate.planning.reg_cli as reg_cli
    import auscultate.statemachine.runner as runner

    monkeypatch.setattr(runner, "run_exam", _accepted)
    monkeypatch.setattr(zcli, "open_session", _accepted)
    monkeypatch.setattr(train, "main", _accepted)
    monkeypatch.setattr(nested, "main", _accepted)
    monkeypatch.setattr(reg_cli, "register", _accepted)
    monkeypatch.setattr(rerun_view, "build_recording", _accepted)
    real_read = o3d.io.read_point_cloud

    def read_guarded(path, *a, **k):  # a header promising 10^9 points must never get here (24 GB)
        if "bomb" in str(path):
            raise Accepted(f"{path}: Open3D was asked to read a file whose header lies about its size")
        return real_read(path, *a, **k)

    monkeypatch.setattr(o3d.io, "read_point_cloud", read_guarded)


def run(argv: list[str], capsys) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as ex:
        cli.main([str(a) for a in argv])
    o = capsys.readouterr()
    code = ex.value.code
    return (code if isinstance(code, int) else 1), o.out, o.err


def refused(argv: list[str], capsys, needle: str | None = None, code: int | None = 2) -> str:
    rc, _out, err = run(argv, capsys)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert "Traceback" not in err, (argv, err)
    assert rc != 0, (argv, "accepted with exit 0", err)
    if code is not None:
        assert rc == code, (argv, rc, err)
    assert len(lines) == 1 and lines[0].startswith(REFUSAL), (argv, err)
    if needle is not None:
        assert needle in lines[0], (argv, lines[0])
    return lines[0]


# ------------------------------------------------------------------------------------ the typer app
def leaf_commands() -> dict[str, object]:
    """``"auscultate exam" -> click command`` for every leaf (sub)command of the app."""
    out: dict[str, object] = {}

    def walk(c: object, path: str) -> None:
        subs = getattr(c, "commands", None)
        if isinstance(subs, dict):
            for n, s in subs.items():
                walk(s, f"{path} {n}")
        else:
            out[path] = c

    walk(typer.main.get_command(cli.app), "auscultate")
    return out


def _base(t: object) -> object:
    """float for ``Annotated[float | None, ...]``, int for ``list[int]``, etc."""
    while True:
        if typing.get_origin(t) is typing.Annotated:
            t = typing.get_args(t)[0]
            continue
        args = [a for a in typing.get_args(t) if a is not type(None)]
        if typing.get_origin(t) in (typing.Union, list, tuple) or (args and type(t).__name__ == "UnionType"):
            t = args[0] if args else t
            if typing.get_origin(t) is None and not typing.get_args(t):
                return t
            continue
        return t


def numeric_options(command: object) -> list[tuple[str, type]]:
    """(``--opt``, float or int) for each numeric option of a command, from its Python signature."""
    cb = command.callback  # type: ignore[attr-defined]
    while hasattr(cb, "__wrapped__"):
        cb = cb.__wrapped__
    hints = typing.get_type_hints(cb, include_extras=True)
    found = []
    for p in command.params:  # type: ignore[attr-defined]
        # the Python hint, else typer's own (a command generated from a spec takes **options)
        desc = getattr(p, "type_descriptor", None)
        t = _base(hints[p.name] if p.name in hints else getattr(desc, "annotation", str))
        if t in (int, float) and p.opts[0].startswith("--"):
            found.append((p.opts[0], t))
    return found


#: what each command needs to get as far as validating its options (a new command with required
#: arguments fails test_every_command_is_swept until it is listed here)
REQUIRED: dict[str, list[str]] = {
    "auscultate replay": [str(FIXTURE)],
    "auscultate view": [str(FIXTURE), "--save", "/tmp/never-written.rrd"],
    "auscultate info": [str(FIXTURE)],
    "auscultate report": [str(FIXTURE), "--out", "/tmp/never-written.html"],
    "auscultate recover": [str(FIXTURE), "/tmp/auscultate-bad-input-never-written.mcap"],
    "auscultate sessions": [str(FIXTURE.parent)],
    "auscultate bench": ["log"],
    "auscultate devices": ["--sim", "--listen", "tcp/127.0.0.1:7"],
    "auscultate register": ["SCAN"],  # replaced by a real scan file
    "auscultate estimators train": ["--structure", "heart"],
    "auscultate estimators evaluate": ["--structure", "heart"],
    "auscultate estimators score": ["README.md", "--structure", "heart"],
    "auscultate cell init": ["/tmp/auscultate-bad-input-never-written", "--cell", "c1"],
}
BAD_FLOATS = ["nan", "inf", "-inf", "1e999", "-nan"]
BAD_INTS = ["99999999999999999999", "-99999999999999999999", "9" * 400, "abc", "1.5", ""]


def test_every_command_is_swept():
    cmds = leaf_commands()
    assert {"auscultate exam", "auscultate devices", "auscultate register", "auscultate estimators train"} <= set(cmds)
    for path, c in cmds.items():
        required = [p for p in c.params if p.required]  # type: ignore[attr-defined]
        assert not required or path in REQUIRED, f"{path} has required parameters; add it to REQUIRED"


@pytest.fixture(scope="module")
def scan(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("scan")
    (d / "scan.ply").write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
                                "property float z\nend_header\n0 0 0\n")
    return d / "scan.ply"


def _numeric_cases(scan: Path) -> list[tuple[list[str], str]]:
    cases = []
    for path, c in leaf_commands().items():
        req = [str(scan) if a == "SCAN" else a for a in REQUIRED.get(path, [])]
        sub = path.split()[1:]
        for opt, t in numeric_options(c):
            for v in BAD_FLOATS if t is float else BAD_INTS:
                cases.append(([*sub, *req, opt, v], f"{path} {opt}"))
    return cases


def test_nan_inf_and_huge_numbers_are_refused_by_every_numeric_option(capsys, no_long_runs, scan):
    cases = _numeric_cases(scan)
    swept = {where for _, where in cases}
    # the sweep reaches every numeric option, including those of commands mounted from other modules
    for must in ("auscultate exam --seed", "auscultate exam --bmi", "auscultate devices --sample-rate",
                 "auscultate devices --bmi", "auscultate replay --tolerance", "auscultate register --height",
                 "auscultate estimators train --max-time-mins", "auscultate estimators evaluate --seed"):
        assert must in swept, must
    for argv, _where in cases:
        refused(argv, capsys)
    print(f"{len(cases)} numeric cases over {len(swept)} options")


# a value of the right type that no command should accept: negative, zero, out of its range
OUT_OF_RANGE = [
    (["exam", "--seed", "-1"], "--seed -1"),
    (["exam", "--seed", str(2**31)], "--seed"),
    (["exam", "--bmi", "99"], "--bmi"),
    (["exam", "--bmi", "-1"], "--bmi"),
    (["exam", "--bmi", "0"], "--bmi"),
    (["devices", "--sim", "--seed", "-1"], "--seed"),
    (["devices", "--sim", "--bmi", "99"], "--bmi"),
    (["devices", "--sim", "--bmi", "-25"], "--bmi"),
    (["devices", "--sim", "--sample-rate", "0"], "--sample-rate"),
    (["devices", "--sim", "--sample-rate", "-4000"], "--sample-rate"),
    (["devices", "--sim", "--sample-rate", "10000000"], "--sample-rate"),
    (["replay", FIXTURE, "--tolerance", "-1"], "tolerance"),
    (["replay", FIXTURE, "--tolerance", "0.5"], "tolerance"),
    (["estimators", "train", "--structure", "heart", "--generations", "0"], "--generations"),
    (["estimators", "train", "--structure", "heart", "--population", "1"], "--population"),
    (["estimators", "train", "--structure", "heart", "--cv", "1"], "--cv"),
    (["estimators", "train", "--structure", "heart", "--max-time-mins", "0"], "--max-time-mins"),
    (["estimators", "train", "--structure", "heart", "--max-time-mins", "-5"], "--max-time-mins"),
    (["estimators", "train", "--structure", "heart", "--n-jobs", "0"], "--n-jobs"),
    (["estimators", "train", "--structure", "heart", "--n-jobs", "-2"], "--n-jobs"),
    (["estimators", "train", "--structure", "heart", "--seed", "-1"], "--seed"),
    (["estimators", "train", "--structure", "heart", "--n-degrade", "-1"], "--n-degrade"),
    (["estimators", "train", "--structure", "heart", "--n-sim", "-1"], "--n-sim"),
    (["estimators", "train", "--structure", "heart", "--window-seconds", "-3"], "--window-seconds"),
    (["estimators", "train", "--structure", "heart", "--nested-folds", "1"], "--nested-folds"),
    (["estimators", "train", "--structure", "heart", "--nested-folds", "-1"], "--nested-folds"),
    (["estimators", "train", "--structure", "heart", "--selection", "best"], "--selection"),
    (["estimators", "evaluate", "--structure", "heart", "--seed", "-1"], "--seed"),
    (["estimators", "evaluate", "--structure", "heart", "--n-degrade", "-1"], "--n-degrade"),
]


@pytest.mark.parametrize("argv,needle", OUT_OF_RANGE, ids=[" ".join(map(str, a[:3])) + f" {a[-1]}" for a, _ in OUT_OF_RANGE])
def test_out_of_range_numbers_are_refused_before_anything_runs(capsys, no_long_runs, argv, needle):
    refused(argv, capsys, needle)


def test_register_height_out_of_range(capsys, no_long_runs, scan):
    for v in ("-1", "0.5", "175"):
        refused(["register", scan, "--height", v], capsys)


# ------------------------------------------------------------------------------------------- config
def _number_keys() -> list[tuple[str, type]]:
    import dataclasses

    keys = []
    for top in dataclasses.fields(ExamConfig):
        sub = top.default_factory() if top.default_factory is not dataclasses.MISSING else None  # type: ignore[misc]
        if sub is None or not dataclasses.is_dataclass(sub):
            continue
        hints = typing.get_type_hints(type(sub))
        keys += [(f"{top.name}.{f.name}", hints[f.name]) for f in dataclasses.fields(sub) if hints[f.name] in (int, float)]
    return keys


CONFIG_BAD = ["nan", "NaN", "inf", "-inf", "1e999", "-1e400", "1e300", "-1e300", "abc", ""]


def test_every_number_key_of_the_config_refuses_non_finite_huge_and_text(capsys):
    keys = _number_keys()
    assert len(keys) >= 28 and ("safety.force_limit_n", float) in keys and ("bo.n_max", int) in keys
    n = 0
    for key, t in keys:
        for v in CONFIG_BAD + (["99999999999999999999999", "2.5"] if t is int else []):
            line = refused(["config", "--set", f"{key}={v}"], capsys)
            assert key in line, line
            n += 1
    print(f"{n} config cases over {len(keys)} keys")


def test_nan_in_a_config_file_is_refused_and_config_never_prints_nan(capsys, tmp_path):
    p = tmp_path / "p.toml"
    for text in ("[safety]\nforce_limit_n = nan\n", "[bo]\nlength_scale_m = inf\n", "[bo]\nn_max = 1e999\n",
                 "[recording]\nseconds = -inf\n", f"[bo]\nn_max = {10**400}\n"):
        p.write_text(text)
        refused(["config", "--config", p], capsys)
    rc, out, _ = run(["config"], capsys)
    assert rc == 0 and "NaN" not in out and "Infinity" not in out


def test_exam_with_nan_settings_is_refused_before_it_starts(capsys, no_long_runs, tmp_path):
    """Before: bo.length_scale_m=nan crashed mid-exam; safety.force_limit_n=nan ran with no force limit."""
    for kv in ("bo.length_scale_m=nan", "safety.force_limit_n=nan", "motion.force_target_n=inf"):
        refused(["exam", "--out", tmp_path / "x", "--set", kv], capsys, kv.split("=")[0])
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize(
    "kv,needle",
    [
        ("motion.force_target_n=20", "12 N"),
        ("motion.force_target_n=12.5", "12 N"),
        ("safety.force_limit_n=8", "motion.force_target_n: 7.0 N is above 5 N"),
        ("motion.v_max=0.1", "safety.v_max"),
        ("motion.w_max=2", "safety.w_max"),
        ("safety.press_speed_max=0.01", "safety.press_speed_max"),
    ],
)
def test_a_motion_setting_the_safety_layer_would_clamp_is_refused_saying_why(capsys, kv, needle):
    line = refused(["config", "--set", kv], capsys, needle)
    assert "safety" in line


def test_a_target_within_the_limits_is_still_accepted(capsys):
    rc, out, err = run(["config", "--set", "motion.force_target_n=12", "--set", "safety.force_limit_n=20",
                        "--set", "motion.force_target_n=17"], capsys)
    assert rc == 0 and "force_target_n = 17.0" in out, err


BAD_CHOICES = ["bo.policy=best", "bo.acquisition=PI", "bo.prior_mode=flat", "registration.patient_sex=x",
               "autonomy=full", "phases=front:liver", "phases=", "bo.early_stop=maybe", "bo.nosuch=1", "nosuch=1",
               "bo=3", "bo.n_max", "=3"]


def test_bad_choices_keys_and_overrides_are_refused(capsys):
    for kv in BAD_CHOICES:
        refused(["config", "--set", kv], capsys)


# -------------------------------------------------------------------------------------------- paths
@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("files")
    f = {
        "missing": d / "missing.mcap",
        "folder": d,
        "text": ROOT / "README.md",
        "magic": d / "magic.mcap",
        "cut100": d / "cut100.mcap",
        "empty": d / "empty.mcap",
        "binary": d / "binary.toml",
    }
    f["magic"].write_bytes(b"\x89MCAP0\r\n")
    f["cut100"].write_bytes(FIXTURE.read_bytes()[:100])
    f["empty"].write_bytes(b"")
    f["binary"].write_bytes(bytes(range(256)))
    return f


@pytest.mark.parametrize("kind", ["missing", "folder", "text", "magic", "cut100", "empty"])
@pytest.mark.parametrize("cmd", ["replay", "view", "info", "report"])
def test_a_log_argument_that_is_not_a_log(capsys, no_long_runs, files, tmp_path, cmd, kind):
    extra = ["--save", tmp_path / "v.rrd"] if cmd == "view" else ["--out", tmp_path / "r.html"] if cmd == "report" else []
    arg = files[kind]
    if cmd == "replay" and kind == "folder":  # replay takes a folder as a library of logs (#28): one with none is refused
        arg = tmp_path
    refused([cmd, arg, *extra], capsys)


@pytest.mark.parametrize("kind", ["missing", "folder", "text", "binary", "magic"])
@pytest.mark.parametrize("cmd", ["exam", "config", "replay"])
def test_a_config_file_that_is_not_toml_or_not_there(capsys, no_long_runs, files, cmd, kind):
    pre = [FIXTURE] if cmd == "replay" else []
    refused([cmd, *pre, "--config", files[kind]], capsys)


def test_readme_is_not_a_config(capsys, files):
    refused(["config", "--config", files["text"]], capsys, "not valid TOML")


def _unwritable(tmp_path: Path) -> list[Path]:
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    return [blocker / "sub", Path("/proc/1/nope"), blocker]


def test_exam_out_that_cannot_be_written_is_refused_first(capsys, no_long_runs, tmp_path):
    for out in _unwritable(tmp_path):
        refused(["exam", "--out", out, *SHORT], capsys, "--out")


def test_view_save_that_cannot_be_written_is_refused_before_the_recording_is_built(capsys, no_long_runs, tmp_path):
    for save in [*_unwritable(tmp_path)[:2], tmp_path, tmp_path / "no" / "such" / "v.rrd"]:
        refused(["view", FIXTURE, "--save", save], capsys, "--save")


def test_report_out_that_cannot_be_written_is_refused_before_the_log_is_read(capsys, tmp_path):
    for out in [*_unwritable(tmp_path)[:2], tmp_path, tmp_path / "no" / "such" / "r.html"]:
        refused(["report", FIXTURE, "--out", out], capsys, "--out")


def test_clean_sources_that_are_not_a_folder_of_wavs(capsys, no_long_runs, tmp_path, files):
    empty = tmp_path / "empty"
    empty.mkdir()
    fake = tmp_path / "fake"
    (fake / "heart").mkdir(parents=True)
    (fake / "heart" / "a.wav").write_text("not audio")
    for folder in (files["missing"], files["text"], empty, fake):
        refused(["exam", "--clean-sources", folder, "--out", tmp_path / "o", *SHORT], capsys, "--clean-sources")
        refused(["devices", "--sim", "--clean-sources", folder], capsys, "--clean-sources")
    assert not (tmp_path / "o").exists()


@pytest.fixture(scope="module")
def bad_scans(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("scans")
    hdr = b"ply\nformat ascii 1.0\nelement vertex 1000000000\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    out = {
        "bomb_ascii.ply": hdr + b"0.1 0.2 0.3\n" * 100,
        "bomb_binary.ply": hdr.replace(b"ascii", b"binary_little_endian") + bytes(1200),
        "bomb_faces.ply": hdr.replace(b"1000000000", b"1") + b"0 0 0\n",
        "bomb.pcd": b"VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1000000000\nHEIGHT 1\n"
        b"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 1000000000\nDATA binary\n" + bytes(1200),
        "noend.ply": b"ply\nformat ascii 1.0\nelement vertex 3\n" + b"x" * 100,
        "badcount.ply": b"ply\nformat ascii 1.0\nelement vertex -5\nproperty float x\nend_header\n",
        "badformat.ply": b"ply\nformat zip 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n",
        "notply.ply": b"this is not a point cloud\n",
        "empty.xyz": b"",
        "scan.txt": b"1 2 3\n",
    }
    # a face element that claims 10^9 faces after one vertex
    out["bomb_faces.ply"] = (b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
                             b"property float z\nelement face 1000000000\nproperty list uchar int vertex_indices\n"
                             b"end_header\n" + bytes(12 + 100))
    paths = {}
    for name, data in out.items():
        (d / name).write_bytes(data)
        paths[name] = d / name
    paths["folder.ply"] = d
    paths["missing.ply"] = d / "missing.ply"
    return paths


def test_register_refuses_files_that_are_not_scans_and_headers_that_lie(capsys, no_long_runs, bad_scans):
    """Before: 10^9 vertices claimed in 1.3 KB grew the process to 24 GB (here: Accepted, never allocated)."""
    for name, path in bad_scans.items():
        line = refused(["register", path], capsys)
        if name.startswith("bomb"):
            assert "declares" in line and "cut short or its header is wrong" in line, line
    assert bad_scans["bomb_ascii.ply"].stat().st_size < 1400


def test_estimators_paths(capsys, no_long_runs, tmp_path, files):
    blocker = tmp_path / "f"
    blocker.write_text("x")
    h = ["--structure", "heart"]
    for argv in (
        ["estimators", "train", *h, "--data", files["missing"]],
        ["estimators", "train", *h, "--data", files["text"]],
        ["estimators", "train", *h, "--data", tmp_path, "--labeled", files["missing"]],
        ["estimators", "train", *h, "--data", tmp_path, "--out", blocker / "models"],
        ["estimators", "evaluate", *h, "--labeled", files["missing"]],
        ["estimators", "evaluate", *h, "--model", files["missing"]],
        ["estimators", "evaluate", *h, "--model", files["text"]],
        ["estimators", "evaluate", *h, "--data", files["missing"], "--model", files["missing"]],
        ["estimators", "score", files["missing"], *h],
        ["estimators", "score", files["text"], *h],
        ["estimators", "score", tmp_path, *h],
        ["estimators", "score", files["text"], *h, "--model", files["folder"]],
    ):
        refused(argv, capsys)


# ---------------------------------------------------------------------------------------- endpoints
BAD_ENDPOINTS = ["garbage", "tcp/127.0.0.1", "tcp/127.0.0.1:99999", "tcp/10.1.2.3:7447", "http://x", ""]


def test_bad_endpoints_of_every_networked_command(capsys, no_long_runs, tmp_path):
    n = 0
    for ep in BAD_ENDPOINTS:
        refused(["exam", "--connect", ep, "--out", tmp_path / "o", *SHORT], capsys)
        refused(["devices", "--sim", "--listen", ep], capsys)
        refused(["abort", "--connect", ep], capsys, code=None)
        refused(["operator", "pause", "--connect", ep], capsys, code=None)
        n += 4
    for cell in ("a/b", "", "x y", "*"):
        refused(["devices", "--sim", "--cell", cell], capsys)
        n += 1
    assert not (tmp_path / "o").exists()


def test_a_tls_listen_endpoint_without_certificates_is_one_line_saying_pass_tls(capsys, no_long_runs):
    for ep in ("tls/127.0.0.1:7447", "quic/127.0.0.1:7447"):
        refused(["devices", "--sim", "--listen", ep], capsys, "--tls")


def test_connect_to_nothing_listening_is_one_line_and_quick(capsys, tmp_path):
    """Before: a traceback (DeviceNotConnected). Now one line naming the endpoint, in seconds."""
    import time

    t0 = time.monotonic()
    line = refused(["exam", "--connect", "tcp/127.0.0.1:1", "--out", tmp_path / "o", *SHORT], capsys)
    assert "tcp/127.0.0.1:1" in line and "auscultate devices" in line and ".rs:" not in line
    line = refused(["abort", "--connect", "tcp/127.0.0.1:1"], capsys, code=1)
    assert line.startswith("abort not delivered:")
    assert time.monotonic() - t0 < 30


# ------------------------------------------------------------------------------------- usage errors
def test_usage_errors_of_every_command_are_one_line(capsys):
    """Unknown option, unknown command, missing argument, bad int, bad choice: one line, exit 2, a hint."""
    cmds = leaf_commands()
    cases: list[list[str]] = [["nosuchcommand"], ["estimators", "nosuch"], ["--bogus"]]
    for path, c in cmds.items():
        sub = path.split()[1:]
        if path != "auscultate bench":  # bench passes unknown options on to the benchmark (below)
            cases.append([*sub, "--definitely-not-an-option"])
        if any(p.required for p in c.params):  # type: ignore[attr-defined]
            cases.append(sub)  # missing argument
    cases += [["estimators", "score", "README.md", "--structure", "brain"], ["exam", "--seed"],
              ["bench", "log", "--events", "abc"], ["bench", "log", "--bogus"], ["bench", "nosuch"],
              ["exam", "--auto", "--step"], ["exam", "--rerun", "maybe"], ["operator", "explode"],
              ["operator", "accept", "--side", "left"], ["exam", "--fault", "arm.explode@Press"]]
    for argv in cases:
        line = refused(argv, capsys)
        if argv[-1].startswith("--definitely") or argv[0] == "nosuchcommand":
            assert "(see auscultate" in line and "--help)" in line, line
    print(f"{len(cases)} usage cases")


def test_bare_groups_still_show_their_help(capsys):
    rc, out, err = run([], capsys)
    assert rc == 2 and "exam" in out + err and "Traceback" not in err


# ---------------------------------------------------------------------------------- read-only mount
def _unshare_ok() -> bool:
    if not shutil.which("unshare"):
        return False
    r = subprocess.run(["unshare", "-rm", "sh", "-c", "mount -t tmpfs -o ro tmpfs /mnt 2>/dev/null || exit 9"],
                       capture_output=True)
    return r.returncode == 0


_RO_SCRIPT = """
import contextlib, io, json, sys
from auscultate import cli
res = []
for argv in json.loads(sys.argv[1]):
    buf = io.StringIO()
    with contextlib.redirect_stderr(buf):
        try:
            cli.main(argv)
            code = 0
        except SystemExit as e:
            code = e.code
    res.append([code, buf.getvalue()])
print(json.dumps(res))
"""


@pytest.mark.skipif(not _unshare_ok(), reason="cannot mount a read-only tmpfs in a user namespace here")
def test_exam_out_and_view_save_on_a_read_only_file_system(tmp_path):
    """A real read-only file system (tmpfs mounted ro in a private mount namespace; root ignores chmod)."""
    import json

    ro = tmp_path / "ro"
    ro.mkdir()
    argvs = [["exam", "--out", f"{ro}/run", *SHORT], ["exam", "--out", str(ro), "--force", *SHORT],
             ["view", str(FIXTURE), "--save", f"{ro}/v.rrd"]]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    script = f'mount -t tmpfs -o ro tmpfs {ro} && exec "$0" -c "$1" "$2"'
    r = subprocess.run(["unshare", "-rm", "sh", "-c", script, sys.executable, _RO_SCRIPT, json.dumps(argvs)],
                       env=env, cwd=ROOT, capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert r.returncode == 0, r.stderr[-2000:]
    for argv, (code, err) in zip(argvs, json.loads(r.stdout.splitlines()[-1]), strict=True):
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert code == 2 and len(lines) == 1 and lines[0].startswith("error:"), (argv, err)
        assert "Read-only file system" in lines[0], lines[0]


def test_main_is_the_console_script():
    """The sweep runs main(argv) in process; the console script calls the same main()."""
    sig = inspect.signature(cli.main)
    assert list(sig.parameters) == ["argv"]


def test_a_listen_port_already_in_use_is_one_line(capsys, monkeypatch):
    import socket

    import auscultate.adapters.zenoh.server as server

    monkeypatch.setattr(server, "DeviceServer", _accepted)  # if the port were taken anyway: fail, not serve
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        line = refused(["devices", "--sim", "--listen", f"tcp/127.0.0.1:{port}"], capsys, "Address already in use")
    assert ".rs:" not in line


def test_replay_under_a_bad_protocol_is_refused(capsys):
    for kv in ("bo.beta=nan", "motion.force_target_n=20", "safety.force_limit_n=inf", "bo.n_max=0"):
        refused(["replay", FIXTURE, "--set", kv], capsys, kv.split("=")[0])
