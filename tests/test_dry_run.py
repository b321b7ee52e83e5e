"""``auscultate exam --dry-run``: the whole exam with every approach stopped at a 5 cm standoff, at half
speed, never a press or a recording; logged as such, and replayed identically. (Against a served real-SDK
cell over TLS: tests/test_real_cell_exam.py.)"""

from __future__ import annotations

import json

import numpy as np

from auscultate.logs import messages as m
from auscultate.logs.mcap_log import read_log, read_metadata
from auscultate.replay.replayer import replay_events
from auscultate.statemachine.config import load_config
from auscultate.statemachine.dryrun import REASON, SPEED_FACTOR, STANDOFF_M
from auscultate.statemachine.runner import RunOptions, run_exam
from auscultate.statemachine.state import fold


def test_dry_run_stops_every_approach_at_the_standoff_and_never_presses_or_records(tmp_path):
    cfg = load_config(None, ["phases=front:heart,front:lung", "bo.n_max=2"])
    res = run_exam(cfg, RunOptions(seed=2, out=tmp_path / "o", rerun="none", dry_run=True))
    assert res.result.exit_code == 0 and res.summary["outcome"] == "done"
    assert res.summary["auscultations"] == 0
    ev = read_log(res.log_path)
    payloads = [e.payload for e in ev]
    assert fold(ev).done
    kinds = {type(p).__name__ for p in payloads}
    assert not kinds & {"PressRequest", "PressResult", "RecordRequest", "Audio", "QualityEstimated"}, kinds
    sel = [p for p in payloads if isinstance(p, m.LocationSelected)]
    sent = [p for p in payloads if isinstance(p, m.MoveLinearRequest) and p.purpose == "approach"]
    # an approach refused as too close to the patient is sent again after a home: the same request twice
    retried = sum(1 for p in payloads if isinstance(p, m.Note) and "going home first" in p.text)
    moves = [mv for i, mv in enumerate(sent) if i == 0 or mv != sent[i - 1]]
    assert len(sent) == len(moves) + retried
    skipped = [p for p in payloads if isinstance(p, m.AttemptSkipped)]
    plans = [p for p in payloads if isinstance(p, m.RegionPlan)]
    n_regions = sum(len(p.region_names) for p in plans)
    # every approach aims at the standoff along the location's normal; each region ends at its first
    # approach that got there (one the device server refused, e.g. a line through the patient, goes on)
    assert len(sel) == len(moves) == len(skipped) >= n_regions >= 6
    for s, mv in zip(sel, moves, strict=True):
        off = np.asarray(mv.pose[:3]) - np.asarray(s.point)
        assert abs(float(np.linalg.norm(off)) - STANDOFF_M) < 1e-6
        assert float(off @ np.asarray(s.normal)) > STANDOFF_M - 1e-6  # outside the skin
    reached = [sk.region for sk in skipped if sk.reason == REASON]
    assert len(reached) == len(set(reached)) == n_regions, [sk.reason for sk in skipped]
    assert all(sk.reason == REASON or sk.reason.startswith("approach ") for sk in skipped)
    v = cfg.motion.v_max * SPEED_FACTOR
    for p in payloads:
        if isinstance(p, (m.MoveLinearRequest, m.HomeRequest)):
            assert p.v_max <= v + 1e-12
    notes = [p.text for p in payloads if isinstance(p, m.Note)]
    assert any(t.startswith("dry run:") for t in notes)
    meta = read_metadata(res.log_path)
    assert meta["exam"]["dry_run"] == "true"
    logged = json.loads(meta["protocol"]["config"])
    assert logged["motion"]["approach_distance_m"] == STANDOFF_M and logged["motion"]["v_max"] == v
    # the dry run replays identically (the replay reads dry_run from the metadata)
    rep, _ = replay_events(ev, meta, path=res.log_path)
    assert rep.identical, rep.to_dict()


def test_an_exam_is_not_a_dry_run(tmp_path):
    cfg = load_config(None, ["phases=front:heart", "bo.n_max=1", "recording.seconds=2"])
    res = run_exam(cfg, RunOptions(seed=2, out=tmp_path / "o", rerun="none"))
    meta = read_metadata(res.log_path)
    assert meta["exam"]["dry_run"] == "false"
    ident = {k: json.loads(v) for k, v in meta["device_identity"].items()}
    assert ident["camera"] == {"implementation": "SimCamera", "device_id": "sim-depth-camera"}
    assert set(ident) == {"arm", "camera", "stethoscope", "operator"}
    assert any(isinstance(e.payload, m.PressResult) for e in read_log(res.log_path))
