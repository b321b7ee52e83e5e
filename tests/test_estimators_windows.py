"""Scoring by windows: the rule, the window features, and that training scores as the run time does."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.ensemble import ExtraTreesRegressor

import auscultate.adapters.sim.sound as sim
from auscultate.estimators import QualityEstimator, load_default
from auscultate.estimators.core import WindowRule, featurize, featurize_windows, window_starts
from auscultate.estimators.evaluate import predict_scores


def test_window_starts_cover_the_recording_and_end_at_its_end() -> None:
    rule = WindowRule(3.0, 3.0, 0.25)
    assert window_starts(12000, 4000, rule) == [0]  # exactly one window: scored whole
    assert window_starts(5000, 4000, rule) == [0]
    assert window_starts(40000, 4000, rule) == [0, 12000, 24000, 28000]
    assert window_starts(36000, 4000, rule) == [0, 12000, 24000]
    assert window_starts(40000, 4000, WindowRule(3.0, 1.5, 0.25)) == [0, 6000, 12000, 18000, 24000, 28000]


@pytest.mark.parametrize(
    ("seconds", "hop", "quantile"), [(0.5, 0.5, 0.25), (3.0, 4.0, 0.25), (3.0, 0.0, 0.25), (3.0, 3.0, 1.5)]
)
def test_bad_window_rule_says_what_is_allowed(seconds: float, hop: float, quantile: float) -> None:
    with pytest.raises(ValueError, match="window rule needs seconds >= 1.0, 0 < hop <= seconds"):
        WindowRule(seconds, hop, quantile)


def test_rule_round_trips_through_model_meta_and_aggregates_by_quantile() -> None:
    rule = WindowRule(3.0, 3.0, 0.25)
    assert WindowRule.from_meta({"windows": rule.as_dict()}) == rule
    assert WindowRule.from_meta({}) is None and WindowRule.from_meta(None) is None
    assert rule.aggregate(np.array([0.2, 0.6, 0.7, 0.8])) == pytest.approx(0.5)  # numpy's linear quantile


def test_window_features_one_row_per_window_and_whole_recording_when_it_fits_one() -> None:
    rng = np.random.default_rng(2)
    rule = WindowRule(3.0, 3.0, 0.25)
    short = sim.synthesize("heart", 0.8, 2.5, 4000, rng)
    rows, flags = featurize_windows(short, 4000, "heart", rule)
    assert rows.shape[0] == 1 and flags == ()
    assert np.array_equal(rows[0], featurize(short, 4000, "heart")[0])
    x = sim.synthesize("heart", 0.8, 10.0, 44100, rng)
    rows, flags = featurize_windows(x, 44100, "heart", rule)
    assert rows.shape[0] == 4 and flags == () and np.isfinite(rows).all()
    # the windows of a stationary recording look alike; each is a 3 s slice, not the whole recording
    whole = featurize(x, 44100, "heart")[0]
    assert not np.allclose(rows[0], whole)
    rows, flags = featurize_windows(np.zeros(40000), 4000, "heart", rule)
    assert flags == ("silent",) and rows.shape == (1, whole.size) and not rows.any()


def test_training_scores_recordings_as_the_run_time_does() -> None:
    """``evaluate.predict_scores`` with window rows (what the report's figures use) equals ``score()``."""
    rng = np.random.default_rng(3)
    rule = WindowRule(3.0, 3.0, 0.25)
    xs = [sim.synthesize("heart", float(q), float(d), 4000, rng) for q, d in ((0.9, 10), (0.4, 7), (0.7, 2))]
    X = np.array([featurize(x, 4000, "heart")[0] for x in xs])
    model = ExtraTreesRegressor(20, random_state=0).fit(
        rng.standard_normal((60, X.shape[1])) + X.mean(axis=0), rng.uniform(0, 1, 60)
    )
    est = QualityEstimator("heart", model, {"windows": rule.as_dict()})
    wins = [featurize_windows(x, 4000, "heart", rule)[0] for x in xs]
    pred = predict_scores(model, X, np.zeros(3, dtype=bool), wins, rule)
    scores = [est.score(x, 4000) for x in xs]
    assert np.allclose(pred, [s.quality for s in scores], atol=1e-12)
    assert [len(s.windows) for s in scores] == [4, 3, 0]  # 2 s: scored whole, no window list
    assert scores[0].quality == pytest.approx(rule.aggregate(np.array(scores[0].windows)))
    assert est.predict_windows(wins[0]) == pytest.approx(scores[0].quality)


def test_default_heart_model_finds_a_noisy_episode() -> None:
    """A 3 s burst of loud broadband noise in a clean 12 s recording: the window holding it scores lowest
    and the recording scores lower than the clean one."""
    heart = load_default("heart")
    assert heart.windows == WindowRule(3.0, 3.0, 0.25)
    assert load_default("lung").windows is None
    rng = np.random.default_rng(4)
    x = sim.synthesize("heart", 0.9, 12.0, 4000, rng)
    noisy = x.copy()
    noisy[6000:18000] += 3.0 * float(np.std(x)) * rng.standard_normal(12000)
    clean_s, noisy_s = heart.score(x, 4000), heart.score(noisy, 4000)
    assert len(noisy_s.windows) == 4
    assert int(np.argmin(noisy_s.windows)) in (0, 1)  # the burst spans samples 6000-18000 (windows 0 and 1)
    assert noisy_s.quality < clean_s.quality - 0.05


def test_default_heart_model_finds_lost_contact_in_one_window() -> None:
    """3 s of digital silence (contact lost) in a clean 10 s recording: that window scores lowest, the
    recording scores lower than the clean one, and no numpy warning escapes."""
    import warnings

    heart = load_default("heart")
    x = sim.synthesize("heart", 0.9, 10.0, 4000, np.random.default_rng(6))
    lost = x.copy()
    lost[12000:24000] = 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        s = heart.score(lost, 4000)
    assert len(s.windows) == 4 and int(np.argmin(s.windows)) == 1
    assert s.quality < heart.score(x, 4000).quality - 0.05
