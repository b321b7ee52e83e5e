"""A library of logs replayed in process and on real Dask clusters (#28): every log gets one result.

The cluster tests start real clusters on loopback: a ``LocalCluster`` of 2 worker processes, and a
scheduler and two workers started as separate processes (``dask scheduler`` / ``dask worker``) over
TCP, one of them killed with SIGKILL in the middle of the run. Logs: the committed fixtures (read only),
copies of them, a freshly generated short exam, a log cut short and a file that is no log.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from auscultate.replay import fleet
from auscultate.replay.cluster import client_for

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = sorted((ROOT / "tests" / "fixtures").glob("*/session.mcap"))
ABORT = ROOT / "tests" / "fixtures" / "heart-abort-s3" / "session.mcap"
#: replayed under this change every fixture diverges at its first decision (the plan in exam.started),
#: which keeps a run over many logs short
EARLY_DIVERGENCE = ["--set", "phases=back:lung"]
AUSCULTATE = [sys.executable, "-m", "auscultate.cli"]
pytest.importorskip("dask.distributed")


def cli(*args: str, timeout: float = 400) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([*AUSCULTATE, *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout,
                          stdin=subprocess.DEVNULL)


def json_lines(stdout: str) -> dict[str, dict]:
    rows = [json.loads(ln) for ln in stdout.splitlines() if ln.strip()]
    by = {r["log"]: r for r in rows}
    assert len(by) == len(rows), "one line per log"
    return by


@pytest.fixture(scope="module")
def library(tmp_path_factory) -> Path:
    """The fixtures (copied), a copy of one, a log cut short before its first complete event, a cut one
    that still holds events, and a file that is not MCAP."""
    d = tmp_path_factory.mktemp("library")
    for f in FIXTURES:
        (d / f.parent.name).mkdir()
        shutil.copy(f, d / f.parent.name / "session.mcap")
    data = ABORT.read_bytes()
    from mcap.reader import make_reader

    with open(ABORT, "rb") as f:
        first = make_reader(f).get_summary().chunk_indexes[0]  # type: ignore[union-attr]
    # inside the first chunk's first zstd block (a cut further in already yields the events of its blocks)
    (d / "cut-empty.mcap").write_bytes(data[: first.chunk_start_offset + 100])
    (d / "garbage.mcap").write_bytes(b"this is no MCAP file\n" * 10)
    return d


def test_paths_files_folders_and_globs_each_log_once(library, tmp_path):
    found = fleet.expand_paths([library, str(library / "heart-*" / "session.mcap"), library / "garbage.mcap"])
    names = sorted(p.relative_to(library).as_posix() for p in found)
    assert names == sorted(["cut-empty.mcap", "garbage.mcap", *(f"{f.parent.name}/session.mcap" for f in FIXTURES)])
    with pytest.raises(fleet.FleetInputError, match="does not exist"):
        fleet.expand_paths([tmp_path / "nope.mcap"])
    with pytest.raises(fleet.FleetInputError, match="matches no log"):
        fleet.expand_paths([str(tmp_path / "*.mcap")])
    with pytest.raises(fleet.FleetInputError, match="holds no .mcap"):
        fleet.expand_paths([tmp_path])


def test_in_process_a_bad_log_does_not_stop_the_rest_and_divergence_is_reported(library):
    """Without --workers the logs run one after another in process; a changed --set makes every fixture
    diverge (with its first divergence in the table and in the JSON lines); unreadable files get lines."""
    logs = [str(library / "garbage.mcap"), *(str(library / f.parent.name / "session.mcap") for f in FIXTURES),
            str(library / "cut-empty.mcap")]
    r = cli("replay", *logs, *EARLY_DIVERGENCE, "--json")
    assert r.returncode == 1, r.stderr[-2000:]
    by = json_lines(r.stdout)
    assert set(by) == set(logs)
    assert by[logs[0]]["status"] == "unreadable" and "not an MCAP file" in by[logs[0]]["detail"]
    assert by[logs[-1]]["status"] == "unreadable" and "no events" in by[logs[-1]]["detail"]
    for log in logs[1:-1]:
        row = by[log]
        assert row["status"] == "diverged" and row["first_divergence"]["type"] == "exam.started", row
        assert "back:lung" in row["first_divergence"]["new"] and "front:heart" in row["first_divergence"]["logged"]
        assert row["pid"] > 0 and row["worker"] == ""  # in process, not on a worker
    progress = [ln for ln in r.stderr.splitlines() if ln.startswith("[")]
    assert len(progress) == len(logs) and progress[-1].startswith(f"[{len(logs)}/{len(logs)}] ")
    assert f"diverged {len(FIXTURES)}" in progress[-1] and "unreadable 2" in progress[-1]
    # the table: counts per result, and the first divergence of each diverged log
    r = cli("replay", *logs, *EARLY_DIVERGENCE)
    assert r.returncode == 1
    text = " ".join(r.stdout.split())
    assert f"diverged {len(FIXTURES)}" in text and "unreadable 2" in text and "identical 0" in text
    assert text.count("exam.started") == len(FIXTURES) and "not an MCAP file" in text


def test_one_log_keeps_its_report_and_many_identical_logs_exit_0(library, tmp_path):
    """A single log path prints today's report; the same log twice (two copies) is a library run."""
    r = cli("replay", str(ABORT), "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["identical"], r.stderr[-1000:]
    shutil.copy(ABORT, tmp_path / "a.mcap")
    shutil.copy(ABORT, tmp_path / "b.mcap")
    r = cli("replay", str(tmp_path / "*.mcap"))
    assert r.returncode == 0, r.stdout + r.stderr[-2000:]
    text = " ".join(r.stdout.split())
    ok = sum(int(text.split(label + " ")[1].split()[0]) for label in ("identical", "equal within tolerance"))
    assert ok == 2 and "diverged 0" in text and "unreadable 0" in text


def _kill_once_then_replay(path: str, opts: fleet.ReplayOptions) -> fleet.LogResult:
    """A task that kills its own worker process (SIGKILL) the first time it runs on a log named
    ``*killonce*``, and every time on ``*killalways*``; otherwise the real replay."""
    p = Path(path)
    marker = p.with_suffix(".killed")
    if "killalways" in p.name or ("killonce" in p.name and not marker.exists()):
        marker.touch()
        os.kill(os.getpid(), signal.SIGKILL)
    return fleet.replay_one(path, opts)


def test_local_cluster_two_workers_every_log_gets_a_result_even_when_a_worker_dies(library, tmp_path):
    """LocalCluster, 2 processes: real replays (one identical, an unreadable cut log, a garbage file), a
    log whose task kills its worker once (rescheduled, then replayed) and one that kills every worker it
    runs on (reported as failed after the scheduler's retries); the run still ends with one result per log."""
    d = tmp_path / "lib"
    d.mkdir()
    shutil.copy(ABORT, d / "ok.mcap")
    for name in ("a-killonce.mcap", "b-killalways.mcap", "c.mcap", "d.mcap"):
        shutil.copy(library / "heart-ro-s2" / "session.mcap", d / name)
    shutil.copy(library / "garbage.mcap", d / "garbage.mcap")
    shutil.copy(library / "cut-empty.mcap", d / "cut.mcap")
    paths = fleet.expand_paths([d])
    opts_early = fleet.ReplayOptions(overrides=("phases=back:lung",))
    with client_for(2, None) as client:
        info = client.scheduler_info()
        assert len(info["workers"]) == 2
        assert all(w.startswith("tcp://127.0.0.1:") for w in info["workers"])
        # the full replay of a fixture on a worker: the same decisions as the log
        (ok,) = list(fleet.run([d / "ok.mcap"], fleet.ReplayOptions(), client))
        assert ok.ok and ok.compared == ok.logged_decisions > 0 and ok.worker.startswith("tcp://127.0.0.1:"), ok
        results = list(fleet.run(paths, opts_early, client, task=_kill_once_then_replay))
    by = {Path(r.log).name: r for r in results}
    assert len(results) == len(paths) and set(by) == {p.name for p in paths}
    assert by["garbage.mcap"].status == "unreadable" and by["cut.mcap"].status == "unreadable"
    assert by["a-killonce.mcap"].status == "diverged" and (d / "a-killonce.killed").exists()  # retried, replayed
    assert by["b-killalways.mcap"].status == "failed" and "every worker that ran it died" in by["b-killalways.mcap"].detail
    for name in ("c.mcap", "d.mcap", "ok.mcap"):
        assert by[name].status == "diverged" and by[name].first_divergence["type"] == "exam.started"
    # on the cluster's worker processes, not here (which of the two gets which short task is the scheduler's)
    assert {r.pid for r in results if r.pid} and all(r.pid != os.getpid() for r in results if r.pid)


def _start(cmd: list[str], log: Path) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log.open("wb"), stderr=subprocess.STDOUT,
                            start_new_session=True)


def test_separate_process_cluster_sigkill_of_a_worker_mid_run(library, tmp_path):
    """`dask scheduler` and two `dask worker` processes over TCP on loopback; `auscultate replay
    --scheduler` on 14 logs; one worker is killed with SIGKILL after the first result: all 14 lines."""
    dask = str(Path(sys.executable).with_name("dask"))
    if not Path(dask).exists():
        pytest.skip("the dask command is not installed next to this Python")
    sched_file = tmp_path / "scheduler.json"
    procs: list[subprocess.Popen[bytes]] = []
    try:
        procs.append(_start([dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--dashboard-address", "127.0.0.1:0",
                             "--scheduler-file", str(sched_file)], tmp_path / "scheduler.log"))
        deadline = time.monotonic() + 120
        while not sched_file.exists() and time.monotonic() < deadline:
            time.sleep(0.2)
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        for i in range(2):
            procs.append(_start([dask, "worker", "--scheduler-file", str(sched_file), "--nworkers", "1", "--nthreads", "1",
                                 "--no-nanny", "--host", "127.0.0.1", "--dashboard-address", "127.0.0.1:0",
                                 "--name", f"w{i}"], tmp_path / f"worker{i}.log"))
        d = tmp_path / "lib"
        d.mkdir()
        for i in range(12):
            shutil.copy(FIXTURES[i % len(FIXTURES)], d / f"log{i:02d}.mcap")
        shutil.copy(library / "garbage.mcap", d / "garbage.mcap")
        shutil.copy(library / "cut-empty.mcap", d / "cut.mcap")
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        p = subprocess.Popen([*AUSCULTATE, "replay", str(d), "--scheduler", address, *EARLY_DIVERGENCE, "--json"], cwd=ROOT,
                             env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL)
        assert p.stdout is not None
        lines = [p.stdout.readline()]  # the first result: both workers are up and working
        victim = procs[1]
        os.kill(victim.pid, signal.SIGKILL)
        victim.wait(30)
        rest, stderr = p.communicate(timeout=400)
        lines += rest.splitlines()
        assert p.returncode == 1, stderr[-2000:]
        by = json_lines("\n".join(lines))
        assert len(by) == 14
        assert by[str(d / "garbage.mcap")]["status"] == "unreadable" and by[str(d / "cut.mcap")]["status"] == "unreadable"
        for i in range(12):
            row = by[str(d / f"log{i:02d}.mcap")]
            assert row["status"] == "diverged" and row["first_divergence"]["type"] == "exam.started", row
        assert "replaying 14 logs on 2 Dask workers" in stderr
    finally:
        for pr in reversed(procs):
            if pr.poll() is None:
                pr.send_signal(signal.SIGTERM)
        for pr in procs:
            try:
                pr.wait(20)
            except subprocess.TimeoutExpired:
                pr.kill()


def test_user_mistakes_and_a_missing_extra_are_one_line_errors(tmp_path):
    from tests.test_cli import one_line_error

    msg = one_line_error(cli("replay", str(ABORT), str(tmp_path / "nope.mcap")))
    assert "nope.mcap does not exist" in msg
    msg = one_line_error(cli("replay", str(ABORT), "--workers", "2", "--scheduler", "tcp://127.0.0.1:8786"))
    assert "give one of them" in msg
    assert "tcp://HOST:PORT" in one_line_error(cli("replay", str(ABORT), "--scheduler", "127.0.0.1"))
    assert "--workers 0" in one_line_error(cli("replay", str(ABORT), "--workers", "0"))
    assert "bo.n_max" in one_line_error(cli("replay", str(ABORT), str(ABORT.parent), "--set", "bo.n_max=0"))
    # nothing listens there: one line, no traceback
    msg = one_line_error(cli("replay", str(ABORT), "--scheduler", "tcp://127.0.0.1:9", timeout=120))
    assert "cannot reach a Dask scheduler" in msg
    # without Dask installed: a line naming the extra
    code = ("import sys; sys.modules['dask'] = None; sys.modules['distributed'] = None; "
            "from auscultate.cli import main; main(sys.argv[1:])")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-c", code, "replay", str(ABORT), "--workers", "2"], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=120)
    assert "auscultate[fleet]" in one_line_error(r)
