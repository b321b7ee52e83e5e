"""The protocol config: the paper's numbers as defaults, TOML + overrides, clear range errors."""

from __future__ import annotations

import pytest

from auscultate.statemachine.config import ConfigError, ExamConfig, config_from_json, load_config, to_toml


def test_defaults_are_the_papers_numbers():
    c = ExamConfig()
    assert c.bo.acquisition == "EI" and c.bo.n_max == 4 and c.bo.threshold == 0.5
    assert (c.bo.alpha_heart, c.bo.alpha_lung) == (0.0938, 0.151)
    assert c.sigma_theta() == (2.12e-4, 9.77e-5, 0.03)
    assert c.bo.length_scale_m == 0.02
    assert c.registration.voxel_m == 0.01 and c.registration.region_radius_m == 0.0389
    m = c.motion
    assert (m.approach_distance_m, m.v_max, m.w_max, m.press_speed, m.force_target_n) == (0.08, 0.065, 1.0, 0.03, 7.0)
    assert c.recording.seconds == 10.0
    assert c.safety.force_limit_n == 15.0


def test_toml_file_and_overrides(tmp_path):
    p = tmp_path / "p.toml"
    p.write_text('phases = ["front:heart"]\n[bo]\nn_max = 3\nacquisition = "UCB"\n')
    c = load_config(p, ["bo.beta=0.5", "motion.force_target_n=6.5", "bo.early_stop=false"])
    assert c.phases == ("front:heart",) and c.bo.n_max == 3 and c.bo.acquisition == "UCB"
    assert c.bo.beta == 0.5 and c.motion.force_target_n == 6.5 and c.bo.early_stop is False
    assert config_from_json(c.to_json()) == c
    assert load_config(None, None) == ExamConfig()
    round_trip = tmp_path / "rt.toml"
    round_trip.write_text(to_toml(c))
    assert load_config(round_trip) == c


@pytest.mark.parametrize(
    "override,match",
    [
        ("bo.n_max=0", r"bo.n_max: 0 is out of range; allowed \[1, 50\]"),
        ("bo.threshold=1.5", r"bo.threshold: 1.5 is out of range"),
        ("motion.v_max=0", r"motion.v_max: 0.0 is out of range; allowed \(0.0"),
        ("bo.acquisition=PI", r"bo.acquisition: 'PI' is not allowed; use one of EI, UCB"),
        ("bo.n_max=three", r"bo.n_max: expected a number"),
        ("bo.nmax=3", r"unknown setting bo.nmax"),
        ("phases=front:heart,side:liver", r"phases: .* is not allowed"),
        ("noequals", r"expected key=value"),
        ("autonomy=yolo", r"autonomy: 'yolo' is not allowed"),
        ("registration.patient_height_m=175", r"registration.patient_height_m: 175.0 is out of range"),
        ("registration.patient_height_m=0.9", r"patient_height_m: 0.9 m is below 1.2 m"),
        ("registration.patient_sex=x", r"registration.patient_sex: 'x' is not allowed"),
    ],
)
def test_bad_values_name_the_key_and_the_allowed_range(override, match):
    with pytest.raises(ConfigError, match=match):
        load_config(None, [override])


def test_bad_files(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[bo\nn_max = ")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(ConfigError, match="cannot be read|not valid TOML"):
        load_config(binary)
