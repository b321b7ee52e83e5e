"""Search policies (Algorithm 1, RO, revisit, bo-plus) and the Table I benchmark protocol."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from auscultate.benchmarks import bench_table1 as bt
from auscultate.planning.acquisition import AcquisitionError, expected_improvement, parse_acquisition
from auscultate.planning.policy import BOPolicy, PolicyError, RegionEnd, Selection, make_policy
from auscultate.planning.prior import PriorMap
from auscultate.planning.types import HEART_LANDMARKS, CandidateSet, Region

TRUTH = bt.ground_truth()


def setup(shift: tuple[float, float] = (0.012, -0.01), scale: float = 1.2, spacing: float = 0.005):
    cands = bt.chest_grid(spacing)
    prior = TRUTH.transformed([shift[0], shift[1], scale])
    regions = [
        Region(
            n, prior.centers[k], np.flatnonzero(np.linalg.norm(cands.xy - prior.centers[k], axis=1) <= 0.03)
        )
        for k, n in enumerate(HEART_LANDMARKS)
    ]
    return cands, prior, regions


def drive(pol, quality: np.ndarray) -> tuple[list[Selection], list[RegionEnd]]:
    sels: list[Selection] = []
    ends: list[RegionEnd] = []
    while (sel := pol.next()) is not None:
        assert pol.next() == sel  # idempotent until observed
        sels.append(sel)
        ends += pol.observe(sel, float(quality[sel.index]))
        assert len(sels) < 1000
    return sels, ends


def test_algorithm1_budget_order_and_no_repeats() -> None:
    cands, prior, regions = setup()
    tq = TRUTH(cands.xy)
    pol = make_policy("bo", cands, regions, prior, n_max=3, early_stop=False)
    sels, ends = drive(pol, tq)
    assert [s.region for s in sels] == [n for n in HEART_LANDMARKS for _ in range(3)]
    assert len({s.index for s in sels}) == len(sels)
    for s in sels:
        reg = regions[HEART_LANDMARKS.index(s.region)]
        assert s.index in set(reg.indices.tolist())
        assert s.acquisition == "EI"
    assert [e.reason for e in ends] == ["budget"] * 4
    for e in ends:
        picked = [s.index for s in sels if s.region == e.region]
        assert e.attempts == 3
        assert e.best_quality == pytest.approx(max(tq[picked]))
        assert e.best_index in picked
    mean, std = pol.posterior()
    assert mean.shape == std.shape == (cands.xy.shape[0],)
    assert pol.observed_indices() == tuple(s.index for s in sels)
    assert pol.theta != (0.0, 0.0, 1.0)


def test_early_stop_ends_region_as_adequate() -> None:
    cands, prior, regions = setup(shift=(0.0, 0.0), scale=1.0)
    tq = TRUTH(cands.xy)
    pol = make_policy("bo", cands, regions, prior, n_max=4, threshold=0.5, early_stop=True)
    sels, ends = drive(pol, tq)
    # a perfect prior: the first press lands on the true peak (0.75 >= 0.5) in every region
    assert len(sels) == 4
    assert all(e.reason == "adequate" and e.attempts == 1 for e in ends)


def test_determinism() -> None:
    cands, prior, regions = setup()
    tq = TRUTH(cands.xy)
    a = drive(make_policy("bo", cands, regions, prior, acquisition="UCB-0.5", n_max=3), tq)
    b = drive(make_policy("bo", cands, regions, prior, acquisition="UCB-0.5", n_max=3), tq)
    assert a == b


def test_out_of_protocol_calls_raise() -> None:
    cands, prior, regions = setup()
    pol = make_policy("bo", cands, regions, prior)
    sel = pol.next()
    assert sel is not None
    fake = Selection(sel.region, sel.index + 1, sel.acquisition, sel.value, sel.theta)
    with pytest.raises(PolicyError, match="not the one proposed"):
        pol.observe(fake, 0.3)
    with pytest.raises(PolicyError, match="finite"):
        pol.observe(sel, float("nan"))
    with pytest.raises(PolicyError, match="unknown policy"):
        make_policy("nope", cands, regions, prior)  # type: ignore[arg-type]
    with pytest.raises(AcquisitionError):
        make_policy("bo", cands, regions, prior, acquisition="PI")
    empty = Region("heart-aortic", np.zeros(2), np.array([], dtype=np.int64))
    with pytest.raises(PolicyError, match="no candidate points"):
        make_policy("bo", cands, [empty], prior)


def test_skip_marks_invalid_and_exhausts() -> None:
    xy = np.array([[0.0, 0.0], [0.01, 0.0], [0.02, 0.0]])
    cands = CandidateSet(np.column_stack([xy, np.zeros(3)]), np.tile([0, 0, 1.0], (3, 1)), xy)
    prior = PriorMap(np.array([[0.0, 0.0]]), np.array([0.75]), 0.02)
    regions = [Region("heart-aortic", np.zeros(2), np.arange(3))]
    pol = make_policy("bo", cands, regions, prior, n_max=3, early_stop=False)
    seen = []
    ends: list[RegionEnd] = []
    for _ in range(3):
        sel = pol.next()
        assert sel is not None and sel.index not in seen
        seen.append(sel.index)
        ends += pol.skip(sel, "unreachable")
    assert pol.next() is None
    assert [e.reason for e in ends] == ["exhausted"]
    assert ends[0].attempts == 0 and ends[0].best_quality is None
    assert pol.gp.n_obs == 0
    assert sorted(pol.invalid_indices()) == [0, 1, 2] and pol.observed_indices() == ()


def test_ro_presses_nearest_landmark_once() -> None:
    cands, prior, regions = setup()
    tq = TRUTH(cands.xy)
    pol = make_policy("ro", cands, regions, prior, threshold=0.5)
    sels, ends = drive(pol, tq)
    assert [s.region for s in sels] == list(HEART_LANDMARKS)
    for s, r in zip(sels, regions, strict=True):
        d = np.linalg.norm(cands.xy[r.indices] - r.landmark_xy, axis=1)
        assert s.index == r.indices[int(np.argmin(d))]
        assert s.acquisition == "RO"
    assert all(e.attempts == 1 for e in ends)


def test_revisit_leaves_and_returns_within_budget() -> None:
    cands, prior, regions = setup()
    tq = TRUTH(cands.xy)
    pol = make_policy("bo-revisit", cands, regions, prior, n_max=3, early_stop=False)
    sels, ends = drive(pol, tq)
    assert [s.region for s in sels[:4]] == list(HEART_LANDMARKS)  # first pass: one reading each
    assert len(sels) == 12 and len({s.index for s in sels}) == 12
    finals = [e for e in ends if e.reason != "left_for_later"]
    assert sorted(e.region for e in finals) == sorted(HEART_LANDMARKS)
    assert all(e.reason == "budget" and e.attempts == 3 for e in finals)
    assert any(e.reason == "left_for_later" for e in ends)


def test_bo_plus_uses_expected_best_of_picks_on_last_reading() -> None:
    cands, prior, regions = setup()
    tq = TRUTH(cands.xy)
    pol = make_policy("bo-plus", cands, regions, prior, n_max=2, early_stop=False)
    assert isinstance(pol, BOPolicy)
    sels, _ = drive(pol, tq)
    assert [s.acquisition for s in sels] == ["EI"] * 4 + ["EBP"] * 4
    assert all(0.0 <= s.value <= 1.0 for s in sels[4:])


def test_acquisitions() -> None:
    m = np.array([0.2, 0.5, 0.5])
    s = np.array([0.1, 0.0, 0.2])
    ei = expected_improvement(m, s, best=0.4)
    assert ei[1] == pytest.approx(0.1)
    assert ei[2] > ei[1] > ei[0] > 0
    assert parse_acquisition("ucb-0.5").name == "UCB-0.5"
    assert parse_acquisition("UCB", beta=1.0).name == "UCB-1.0"
    np.testing.assert_allclose(parse_acquisition("UCB-1.5")(m, s, 0.0), m + 1.5 * s)


def test_table1_seeded_run_is_identical_and_spar_wins_at_budget_3() -> None:
    kw = dict(runs=6, seed=3, policies=("bo",), acquisitions=("EI",), budgets=(3,))
    a = bt.simulate(**kw)  # type: ignore[arg-type]
    b = bt.simulate(**kw)  # type: ignore[arg-type]
    assert [c.row() for c in a] == [c.row() for c in b]
    by = {c.prior: c for c in a}
    assert by["spar"].mean > by["fixed"].mean and by["spar"].mean > by["zero"].mean
    assert all(c.mean <= c.oracle + 1e-12 for c in a)


def test_table1_json_rows(capsys: pytest.CaptureFixture[str]) -> None:
    rc = bt.main(
        [
            "--runs",
            "2",
            "--json",
            "--acquisitions",
            "UCB-0.5",
            "--budgets",
            "3",
            "--policies",
            "bo,bo-revisit",
        ]
    )
    assert rc == 0
    rows = json.loads(capsys.readouterr().out)
    assert len(rows) == 4
    for r in rows:
        assert {"acquisition", "prior", "budget", "mean", "ci95", "oracle"} <= set(r)
        assert r["acquisition"] == "UCB-0.5" and r["budget"] == 3 and len(r["ci95"]) == 2
    assert {(r["policy"], r["prior"]) for r in rows} == {
        ("bo", "zero"),
        ("bo", "fixed"),
        ("bo", "spar"),
        ("bo-revisit", "spar"),
    }
    assert bt.main(["--acquisitions", "PI"]) == 2


def test_table1_parallel_gives_the_same_numbers() -> None:
    kw = dict(runs=2, seed=5, policies=("bo",), acquisitions=("UCB-1.0",), budgets=(2,))
    one = bt.simulate(**kw)  # type: ignore[arg-type]
    two = bt.simulate(**kw, jobs=2)  # type: ignore[arg-type]
    assert [c.row() for c in one] == [c.row() for c in two]


@settings(max_examples=12, deadline=None)
@given(
    kind=st.sampled_from(["bo", "bo-revisit", "bo-ebp", "bo-plus", "ro"]),
    mode=st.sampled_from(["zero", "fixed", "spar"]),
    n_max=st.integers(1, 4),
    early=st.booleans(),
    seed=st.integers(0, 1000),
)
def test_policy_invariants_under_random_readings(
    kind: str, mode: str, n_max: int, early: bool, seed: int
) -> None:
    cands, prior, regions = setup(spacing=0.01)
    rng = np.random.default_rng(seed)
    quality = rng.uniform(0, 1, cands.xy.shape[0])
    pol = make_policy(kind, cands, regions, prior, n_max=n_max, early_stop=early, prior_mode=mode)  # type: ignore[arg-type]
    sels: list[Selection] = []
    finals: dict[str, RegionEnd] = {}
    while (sel := pol.next()) is not None:
        sels.append(sel)
        if rng.uniform() < 0.15:
            ends = pol.skip(sel, "unreachable")
        else:
            ends = pol.observe(sel, float(quality[sel.index]))
        for e in ends:
            if e.reason != "left_for_later":
                assert e.region not in finals
                finals[e.region] = e
        assert len(sels) < 500
    assert len({s.index for s in sels}) == len(sels)  # each point proposed once
    assert set(finals) == set(HEART_LANDMARKS)
    cap = 1 if kind == "ro" else n_max
    for e in finals.values():
        assert e.attempts <= cap
        if e.reason == "adequate":
            assert early and e.best_quality is not None and e.best_quality >= 0.5
        if e.reason == "budget":
            assert e.attempts == cap


def test_ebp_posterior_concentrates_on_the_true_shift() -> None:
    from auscultate.planning.policy import BestOfPicksSelector
    from auscultate.planning.spargp import SparGP

    cands, prior, regions = setup(shift=(0.012, -0.01), scale=1.0)
    gp = SparGP(prior, "spar")
    idx = np.concatenate([r.indices[::9] for r in regions])
    gp.observe_many(cands.xy[idx], TRUTH(cands.xy[idx]))
    sel = BestOfPicksSelector(gp)
    w, c = sel.posterior()
    assert w.sum() == pytest.approx(1.0)
    t_mean = w @ sel.grid
    # the prior is the truth moved by +shift, so theta's translation should come out near -shift
    np.testing.assert_allclose(t_mean, [-0.012, 0.01], atol=3e-3)
