"""`auscultate.estimators.cli`: score (text and --json), one-line errors with exit code 2."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import soundfile as sf
from typer.testing import CliRunner

import auscultate.adapters.sim.sound as sim
from auscultate.estimators.cli import app

runner = CliRunner()


def _wav(path: Path, q: float = 0.8, seconds: float = 10.0) -> Path:
    sf.write(path, sim.synthesize("heart", q, seconds, 4000, np.random.default_rng(1)), 4000)
    return path


def test_score_json_lines(tmp_path: Path) -> None:
    a, b = _wav(tmp_path / "a.wav", 0.9), _wav(tmp_path / "b.wav", 0.1)
    res = runner.invoke(app, ["score", "--structure", "heart", str(a), str(b), "--json"])
    assert res.exit_code == 0, res.output
    rows = [json.loads(line) for line in res.stdout.strip().splitlines()]
    assert [r["file"] for r in rows] == [str(a), str(b)]
    assert all(0.0 <= r["quality"] <= 1.0 for r in rows)
    assert rows[0]["quality"] > rows[1]["quality"]


def test_score_text_and_flags(tmp_path: Path) -> None:
    short = tmp_path / "short.wav"
    sf.write(short, np.zeros(100), 4000)
    res = runner.invoke(app, ["score", "--structure", "lung", str(short)])
    assert res.exit_code == 0
    assert "0.000" in res.stdout and "too_short" in res.stdout


def test_bad_inputs_exit_2_one_line(tmp_path: Path) -> None:
    stereo = tmp_path / "st.wav"
    sf.write(stereo, np.zeros((8000, 2)), 4000)
    bad = tmp_path / "bad.wav"
    bad.write_bytes(b"RIFF nonsense")
    for args in (
        ["score", "--structure", "heart", str(stereo)],
        ["score", "--structure", "heart", str(bad)],
        ["score", "--structure", "heart", str(tmp_path / "missing.wav")],
        ["score", "--structure", "heart", "--model", str(tmp_path / "no.joblib"), str(stereo)],
    ):
        res = runner.invoke(app, args)
        assert res.exit_code == 2, (args, res.output)
        err = res.stderr.strip()
        assert err.startswith("error: ") and "\n" not in err and "Traceback" not in res.output


def test_help_lists_commands() -> None:
    res = runner.invoke(app, ["--help"])
    assert res.exit_code == 0
    for cmd in ("train", "evaluate", "score"):
        assert cmd in res.stdout


def test_evaluate_and_train_reject_missing_data(tmp_path: Path) -> None:
    for args in (
        ["evaluate", "--structure", "heart", "--data", str(tmp_path / "none")],
        ["train", "--structure", "lung", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "m")],
    ):
        res = runner.invoke(app, args)
        assert res.exit_code == 2, (args, res.output)
        assert res.stderr.strip().startswith("error: ") and "\n" not in res.stderr.strip()


def test_train_rejects_a_bad_window_rule_in_one_line(tmp_path: Path) -> None:
    res = runner.invoke(
        # an existing --data folder: the window rule is checked whether or not ../shared is there
        app, ["train", "--structure", "heart", "--data", str(tmp_path), "--window-seconds", "0.5", "--out", str(tmp_path / "m")]
    )
    assert res.exit_code == 2, res.output
    err = res.stderr.strip()
    assert err.startswith("error: window rule needs seconds >= 1.0") and "\n" not in err
    assert not (tmp_path / "m").exists()


def test_train_nested_folds_runs_the_nested_cv_and_checks_its_arguments(tmp_path: Path) -> None:
    """`train --nested-folds K` goes to the nested CV with the same options: a bad fold count or a
    missing data folder is a one-line error, and no model or report is written."""
    for extra, msg in (
        (["--data", str(tmp_path), "--nested-folds", "1"], "error: need at least 2 outer folds"),
        (["--data", str(tmp_path / "none"), "--nested-folds", "5"], "error: data folder"),
    ):
        res = runner.invoke(app, ["train", "--structure", "heart", *extra, "--out", str(tmp_path / "m")])
        assert res.exit_code == 2, res.output
        err = res.stderr.strip()
        assert err.startswith(msg) and "\n" not in err, err
    assert not (tmp_path / "m").exists()


def test_score_json_lists_the_window_scores(tmp_path: Path) -> None:
    a = _wav(tmp_path / "a.wav", 0.9, seconds=10.0)
    res = runner.invoke(app, ["score", "--structure", "heart", str(a), "--json"])
    row = json.loads(res.stdout)
    assert len(row["windows"]) == 4 and min(row["windows"]) <= row["quality"] <= max(row["windows"])
    res = runner.invoke(app, ["score", "--structure", "lung", str(a), "--json"])
    assert json.loads(res.stdout)["windows"] == []


def test_evaluate_a_clinics_labelled_folder(tmp_path: Path) -> None:
    """``evaluate --labeled``: the committed model on a folder of rated recordings, no data root needed;
    AUC, MAE and Spearman against the ratings, each with a patient-bootstrap interval."""
    from tests.test_estimators_train import _labeled_folder

    folder = _labeled_folder(tmp_path)
    res = runner.invoke(app, ["evaluate", "--structure", "heart", "--labeled", str(folder), "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["n_real"] == 12 and out["spearman_real"] > 0.7 and out["auc_real"] > 0.8, out
    ci = out["intervals"]
    assert set(ci) == {"auc_real", "mae_real", "spearman_real"} and ci["mae_real"]["n_groups"] == 12
    for key in ci:
        assert ci[key]["lo"] <= out[key] <= ci[key]["hi"], key
    text = runner.invoke(app, ["evaluate", "--structure", "heart", "--labeled", str(folder)])
    assert text.exit_code == 0 and "95 % interval" in text.stdout and "(12 patients)" in text.stdout
    sf.write(folder / "r3.wav", np.zeros((8000, 2)), 4000)  # a stereo file among them: named, exit 2
    bad = runner.invoke(app, ["evaluate", "--structure", "heart", "--labeled", str(folder)])
    err = bad.stderr.strip()
    assert bad.exit_code == 2 and "r3.wav has 2 channels" in err and "\n" not in err
    (folder / "labels.csv").unlink()
    missing = runner.invoke(app, ["evaluate", "--structure", "heart", "--labeled", str(folder)])
    assert missing.exit_code == 2 and "has no labels.csv" in missing.stderr
