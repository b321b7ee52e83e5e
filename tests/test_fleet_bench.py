"""The studies on Dask give the numbers they give in process (#28): results depend on the seeds alone."""

from __future__ import annotations

import json

import pytest

from auscultate.benchmarks import bench_exam as be
from auscultate.benchmarks import bench_table1 as bt

pytest.importorskip("dask.distributed")
TINY = ["--set", "phases=front:heart", "--set", "recording.seconds=1", "--set", "bo.n_max=1"]
#: timings of the machine, not results of the exams
WALL = {"registration_time_s", "total_time_s", "total_time_s_max"}


def _json(main, argv, capsys) -> object:
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out)


def test_table1_on_two_dask_workers_gives_the_numbers_of_one_process(capsys):
    argv = ["--runs", "3", "--policies", "bo", "--acquisitions", "EI,UCB-1.0", "--budgets", "3", "--json"]
    one = _json(bt.main, argv, capsys)
    two = _json(bt.main, [*argv, "--workers", "2"], capsys)
    assert len(one) == 6 and one == two  # every mean and interval, exactly


def test_bench_exam_on_two_dask_workers_gives_the_figures_of_one_process(capsys):
    one = _json(be.main, ["--patients", "1", *TINY, "--json"], capsys)
    two = _json(be.main, ["--patients", "1", *TINY, "--json", "--workers", "2"], capsys)
    assert len(one["per_patient"]) == len(be.POLICIES) == len(two["per_patient"])
    for a, b in zip(one["per_patient"], two["per_patient"], strict=True):
        assert a["registration_time_s"] > 0 and b["registration_time_s"] > 0
        assert {k: v for k, v in a.items() if k not in WALL} == {k: v for k, v in b.items() if k not in WALL}
    for a, b in zip(one["methods"], two["methods"], strict=True):
        assert {k: v for k, v in a.items() if k not in WALL} == {k: v for k, v in b.items() if k not in WALL}


def test_bad_cluster_options_of_the_benchmarks(capsys):
    assert bt.main(["--runs", "2", "--workers", "0"]) == 2
    assert "--workers 0" in capsys.readouterr().err
    assert bt.main(["--runs", "2", "--jobs", "2", "--workers", "2"]) == 2
    assert be.main(["--patients", "1", "--scheduler", "nowhere"]) == 2
    assert "tcp://HOST:PORT" in capsys.readouterr().err
    assert be.main(["--patients", "1", "--set", "bo.n_max=0"]) == 2
    assert "bo.n_max" in capsys.readouterr().err
