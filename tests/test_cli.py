"""The command line as a user runs it: outputs, exit codes, one-line errors, determinism across runs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from auscultate.logs.codec import encode_event
from auscultate.logs.mcap_log import read_log

ROOT = Path(__file__).resolve().parents[1]
SHORT = ["--set", "phases=front:heart", "--set", "recording.seconds=2", "--set", "bo.n_max=2"]


def cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "auscultate.cli", *args], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=timeout, stdin=subprocess.DEVNULL)


def one_line_error(r: subprocess.CompletedProcess[str]) -> str:
    assert r.returncode == 2, (r.returncode, r.stderr[-1500:])
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip()]
    assert lines and lines[-1].startswith("error:"), r.stderr
    assert "Traceback" not in r.stderr
    return " ".join(lines)


@pytest.fixture(scope="module")
def exam_dirs(tmp_path_factory):
    base = tmp_path_factory.mktemp("cli")
    runs = []
    for name in ("a", "b"):
        out = base / name
        r = cli("exam", "--seed", "11", "--out", str(out), "--json", *SHORT)
        assert r.returncode == 0, r.stderr[-2000:]
        runs.append((out, json.loads(r.stdout)))
    return runs


def test_exam_writes_log_view_wavs_and_summary(exam_dirs):
    out, summary = exam_dirs[0]
    assert (out / "session.mcap").exists() and (out / "session.rrd").exists()
    assert json.loads((out / "summary.json").read_text()) == summary
    assert summary["outcome"] == "done" and len(summary["regions"]) == 4
    for r in summary["regions"]:
        assert r["attempts"] >= 1 and 0.0 <= r["best_quality"] <= 1.0 and len(r["best_location"]) == 3
        assert (out / r["wav"]).exists()


def test_two_exams_with_the_same_seed_make_the_same_decisions_byte_for_byte(exam_dirs):
    (a, _), (b, _) = exam_dirs
    ea = [encode_event(e) for e in read_log(a / "session.mcap") if e.kind != "input"]
    eb = [encode_event(e) for e in read_log(b / "session.mcap") if e.kind != "input"]
    assert len(ea) > 50 and ea == eb


def test_replay_of_the_exam_is_identical_and_a_changed_protocol_diverges(exam_dirs):
    out, _ = exam_dirs[0]
    r = cli("replay", str(out / "session.mcap"))
    assert r.returncode == 0 and r.stdout.startswith("identical: "), r.stdout + r.stderr[-1000:]
    r = cli("replay", str(out / "session.mcap"), "--set", "bo.acquisition=UCB", "--json")
    assert r.returncode == 1
    rep = json.loads(r.stdout)
    assert not rep["identical"] and rep["divergences"][0]["type"] == "exam.location_selected"


def test_view_and_info(exam_dirs, tmp_path):
    out, _ = exam_dirs[0]
    r = cli("view", str(out / "session.mcap"), "--save", str(tmp_path / "v.rrd"))
    assert r.returncode == 0 and (tmp_path / "v.rrd").stat().st_size > 10_000, r.stderr
    r = cli("info", str(out / "session.mcap"))
    info = json.loads(r.stdout)
    assert info["done"] and info["events"] > 100 and not info["recovered"]


def test_a_fault_that_aborts_exits_3_with_the_reason(tmp_path):
    r = cli("exam", "--seed", "2", "--out", str(tmp_path / "f"), "--rerun", "none", "--fault", "arm.force_spike@Press", *SHORT)
    assert r.returncode == 3, r.stderr[-1500:]
    assert "aborted safely" in r.stderr
    summary = json.loads((tmp_path / "f" / "summary.json").read_text())
    assert summary["outcome"] == "aborted" and "force" in summary["reason"]


@pytest.mark.parametrize(
    "args,needle",
    [
        (["exam", "--set", "bo.n_max=0"], "bo.n_max: 0 is out of range"),
        (["exam", "--set", "motion.force_target_n=abc"], "expected a number"),
        (["exam", "--config", "/nonexistent/p.toml"], "does not exist"),
        (["exam", "--rerun", "maybe"], "--rerun 'maybe'"),
        (["exam", "--fault", "arm.explode@Press"], "unknown fault kind"),
        (["exam", "--fault", "camera.empty@Press"], "cannot happen in state 'Press'"),
        (["exam", "--bmi", "80"], "--bmi 80.0: out of range"),
        (["replay", "/nonexistent/session.mcap"], "does not exist"),
        (["info", "README.md"], "not an MCAP file"),
        (["view", "pyproject.toml", "--save", "/tmp/x.rrd"], "not an MCAP file"),
        (["bench", "nosuchbench"], "no benchmark named"),
        (["exam", "--supervised"], "needs an operator at a terminal"),
        (["replay", "tests/fixtures/heart-abort-s3/session.mcap", "--tolerance", "0.5"], "tolerance must be"),
    ],
)
def test_user_mistakes_get_one_line_errors(args, needle):
    msg = one_line_error(cli(*args))
    assert needle in msg, msg


def test_non_empty_out_folder_needs_force(tmp_path):
    (tmp_path / "x.txt").write_text("keep me")
    msg = one_line_error(cli("exam", "--out", str(tmp_path), "--rerun", "none", *SHORT))
    assert "not empty" in msg and "--force" in msg
    assert (tmp_path / "x.txt").read_text() == "keep me"


def test_bad_config_file(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[bo\n")
    assert "not valid TOML" in one_line_error(cli("exam", "--config", str(p)))
    p.write_text("[bo]\nthreshold = 2.0\n")
    assert "bo.threshold: 2.0 is out of range" in one_line_error(cli("config", "--config", str(p)))


def test_truncated_log_is_recovered_by_info_and_replay_reports_how_far(exam_dirs, tmp_path):
    out, _ = exam_dirs[0]
    data = (out / "session.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    info = json.loads(cli("info", str(cut)).stdout)
    assert info["recovered"] and "cut short" in info["note"]
    r = cli("replay", str(cut))
    # the part that is there replays identically, and the report says where the log ends (#26)
    assert r.returncode == 0 and "diverged" not in r.stdout, r.stdout
    assert f"cut short at seq {info['events'] + 1}: " in r.stdout and "decisions identical" in r.stdout
    # a complete log written now carries the audit chain, and verifies
    r = cli("info", "--verify", str(out / "session.mcap"))
    assert r.returncode == 0 and r.stdout.startswith("intact: ") and "final sha256" in r.stdout, r.stdout
    r = cli("info", "--verify", str(cut))
    assert r.returncode == 1 and "no final link: the log was cut short" in r.stdout, r.stdout
    rec = tmp_path / "recovered.mcap"
    r = cli("recover", str(cut), str(rec))
    assert r.returncode == 0 and "cut short" in r.stderr, r.stderr
    info2 = json.loads(cli("info", str(rec)).stdout)
    assert not info2["recovered"] and info2["events"] == info["events"] and info2["chain"] == "cut"


def test_help_describes_every_option():
    r = cli("exam", "--help")
    for opt in ("--seed", "--out", "--config", "--set", "--force", "--connect", "--rerun", "--fault", "--supervised", "--json"):
        assert opt in r.stdout
    r = cli("--help")
    for cmd in ("exam", "replay", "view", "devices", "operator", "abort", "register", "estimators", "bench", "config", "faults"):
        assert cmd in r.stdout


def test_heart_estimates_in_the_log_carry_their_window_scores(tmp_path):
    """A 7 s heart recording is scored by its three 3 s windows; the log keeps each window's score."""
    import numpy as np

    from auscultate.logs.messages import QualityEstimated

    out = tmp_path / "w"
    args = ["--set", "phases=front:heart", "--set", "recording.seconds=7", "--set", "bo.n_max=2"]
    r = cli("exam", "--seed", "5", "--out", str(out), "--json", *args)
    assert r.returncode == 0, r.stderr[-2000:]
    qs = [e.payload for e in read_log(out / "session.mcap") if isinstance(e.payload, QualityEstimated)]
    scored = [q for q in qs if not q.flags]
    assert scored and all(len(q.windows) == 3 for q in scored)
    assert all(q.quality == pytest.approx(float(np.quantile(q.windows, 0.25))) for q in scored)


def test_click_usage_errors_are_short_not_tracebacks():
    """An unknown option or a missing argument prints one line, ``error: ...`` with a hint to the command's
    help, and exits 2 (typer vendors click as typer._click in newer releases; both kinds of exception are
    caught). Was: click's usage message, four lines."""
    for args, needle in ((["exam", "--bogus"], "no such option: --bogus"),
                         (["estimators", "score", "--structure", "heart"], "missing argument")):
        r = cli(*args)
        assert r.returncode == 2, (args, r.stderr[-800:])
        line = one_line_error(r)
        assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert needle in line.lower() and f"(see auscultate {args[0]}" in line and "--help)" in line, line



def test_bench_markdown_sections_are_replaced_one_benchmark_at_a_time(tmp_path) -> None:
    from auscultate import benchmarks

    md = tmp_path / "measured.md"
    benchmarks.update_markdown(str(md), "table1", benchmarks.markdown_section("table1", ["--runs", "2"], "T1 v1\n", "d1", "m1"))
    benchmarks.update_markdown(str(md), "exam", benchmarks.markdown_section("exam", [], "EXAM v1\n", "d2", "m2"))
    benchmarks.update_markdown(str(md), "table1", benchmarks.markdown_section("table1", ["--runs", "50"], "T1 v2\n", "d3", "m3"))
    text = md.read_text()
    assert text.startswith("# Measured\n")
    assert "T1 v1" not in text and "T1 v2" in text and "EXAM v1" in text
    assert "`auscultate bench table1 --runs 50`, d3, on m3." in text
    # sections in the order of `bench all` (table1 before exam), each once, separated by a blank line
    assert text.index("## table1") < text.index("## exam") and text.count("## table1") == 1
    assert "```\n\n## exam" in text


def test_bench_writes_its_table_into_the_markdown_file(tmp_path) -> None:
    from typer.testing import CliRunner

    from auscultate.cli import app

    md = tmp_path / "m.md"
    r = CliRunner().invoke(app, ["bench", "bo_step", "--markdown", str(md), "--repeats", "3", "--obs", "4"])
    assert r.exit_code == 0, r.output
    text = md.read_text()
    assert "`auscultate bench bo_step --repeats 3 --obs 4`" in text and "cores" in text
    assert "One BO step" in text  # the benchmark's own table, as printed
    bad = CliRunner().invoke(app, ["bench", "all", "--runs", "3"])
    assert bad.exit_code == 2
    nope = CliRunner().invoke(app, ["bench", "nosuch"])
    assert nope.exit_code == 2 and "known: all," in nope.output
