"""One spec of the training options: the ``python -m`` parsers and the ``auscultate estimators train``
command are generated from it, and the model card is a pure rendering of the committed reports."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

import auscultate.estimators.nested as nested_mod
import auscultate.estimators.train as train_mod
from auscultate.estimators.card import render_card, render_details, write_model_card
from auscultate.estimators.cli import app
from auscultate.estimators.spec import NestedSpec, TrainSpec, build_parser, options, spec_from_args, to_argv

MODELS = Path(train_mod.__file__).resolve().parent / "models"


def _parse(cls: type[TrainSpec], argv: list[str]) -> Any:
    return spec_from_args(cls, build_parser(cls, "x", "").parse_args(argv))


def test_every_field_is_an_option_of_both_parsers_with_its_default() -> None:
    train_flags = {a.dest: a for a in build_parser(TrainSpec, "x", "")._actions if a.dest != "help"}
    nested_flags = {a.dest: a for a in build_parser(NestedSpec, "x", "")._actions if a.dest != "help"}
    names = [f.name for f in dataclasses.fields(TrainSpec)]
    assert sorted(train_flags) == sorted(names)
    assert sorted(nested_flags) == sorted([*names, "outer_folds", "first_assignment", "assignments"])
    for f in dataclasses.fields(NestedSpec):
        a = nested_flags[f.name]
        assert a.help == f.metadata["help"].replace("%", "%%") and a.help, f.name
        if f.default is not dataclasses.MISSING:
            assert a.default == f.default, f.name
    assert train_flags["structure"].required and train_flags["structure"].choices == ("heart", "lung")
    assert train_flags["selection"].choices == ("average", "inner-cv")
    # the per-structure defaults of the procedure
    heart, lung = _parse(TrainSpec, ["--structure", "heart"]), _parse(TrainSpec, ["--structure", "lung"])
    assert (heart.degrade_copies, heart.augment_copies, heart.feature_set) == (6, 0, "all")
    assert (lung.degrade_copies, lung.augment_copies, lung.feature_set) == (48, 96, "detectors")
    assert heart.window_rule() is not None and heart.window_rule().seconds == 3.0  # type: ignore[union-attr]
    assert lung.window_rule() is None
    paper = _parse(TrainSpec, ["--structure", "lung", "--paper-budget", "--generations", "3"])
    assert (paper.generations, paper.population, paper.max_time_mins) == (100, 100, 1440.0)


def test_a_spec_written_back_as_options_parses_to_itself() -> None:
    spec = NestedSpec(
        "lung",
        no_data=True,
        generations=3,
        max_time_mins=1.5,
        selection="average",
        window_seconds=2.0,
        labeled=Path("/tmp/lab"),
        sim_module="",
        assignments=2,
    )
    argv = to_argv(spec)
    assert argv[:2] == ["--structure", "lung"] and "--no-data" in argv and "--population" not in argv
    assert _parse(NestedSpec, argv) == spec
    with pytest.raises(dataclasses.FrozenInstanceError):
        spec.seed = 1  # type: ignore[misc]


def test_the_typer_command_builds_the_spec_itself(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """``auscultate estimators train`` hands ``run_train`` (or ``run_nested``) the spec the ``python -m``
    parser gives for the same options, and records a ``python -m`` command that makes it."""
    seen: list[tuple[Any, str]] = []

    def fake(spec: Any, command: str, **_: Any) -> int:
        seen.append((spec, command))
        return 0

    monkeypatch.setattr(train_mod, "run_train", fake)
    monkeypatch.setattr(nested_mod, "run_nested", fake)
    argv = ["--structure", "heart", "--out", str(tmp_path), "--generations", "3", "--selection", "inner-cv"]
    res = CliRunner().invoke(app, ["train", *argv, "--no-data"])
    assert res.exit_code == 0, res.output
    spec, command = seen[-1]
    assert type(spec) is TrainSpec and spec == _parse(TrainSpec, [*argv, "--no-data"])
    assert command.startswith("python -m auscultate.estimators.train --structure heart --data ")
    assert command.endswith(f"--out {tmp_path} --generations 3 --selection inner-cv --no-data")
    assert _parse(TrainSpec, command.split()[3:]) == spec
    data = ["--data", str(tmp_path)]  # an existing folder: holds without ../shared
    res = CliRunner().invoke(app, ["train", *argv, *data, "--nested-folds", "3", "--assignments", "2"])
    assert res.exit_code == 0, res.output
    spec, command = seen[-1]
    assert type(spec) is NestedSpec and spec == _parse(
        NestedSpec, [*argv, *data, "--outer-folds", "3", "--assignments", "2"]
    )
    assert command.startswith("python -m auscultate.estimators.nested --structure heart")
    # every spec field is an option of the typer command
    res = CliRunner().invoke(app, ["train", "--help"], env={"COLUMNS": "300"})
    for o in options(NestedSpec):
        if o.name != "outer_folds":
            assert o.flag in res.stdout, o.flag


@pytest.mark.parametrize("structure", ["heart", "lung"])
def test_committed_cards_are_the_rendering_of_the_committed_reports(structure: str) -> None:
    """The card and its details are what the renderer gives from the committed reports; the card is
    short, links to its details and to the studies file beside it, and renders without I/O."""
    rep = json.loads((MODELS / f"report_{structure}.json").read_text())
    nest = json.loads((MODELS / f"nested_{structure}.json").read_text())
    card = render_card(rep, nest)
    assert card == (MODELS / f"MODEL_CARD_{structure}.md").read_text()
    assert render_details(rep, nest) == (MODELS / f"DETAILS_{structure}.md").read_text()
    assert len(card.split()) < 2000, "a model card is read in a few minutes"
    for link in (f"DETAILS_{structure}.md", f"STUDIES_{structure}.md"):
        assert f"]({link})" in card and (MODELS / link).is_file()
    for section in ("## Intended use", "## Training data and labels", "## Metrics", "## Limitations"):
        assert section in card
    assert "## How to retrain" in card and f"Command: `{rep['command']}`" in card
    assert "**Not independent evidence.**" in card
    # without the nested report, its figures and column are gone
    assert "nested CV of the whole procedure, pooled" not in render_card(rep)


def test_heart_card_says_which_nested_figures_saw_the_selection_rule() -> None:
    rep = json.loads((MODELS / "report_heart.json").read_text())
    nest = json.loads((MODELS / "nested_heart.json").read_text())
    auc = {a["fold_seed"]: f"{a['pooled']['auc_real']:.4f}" for a in nest["assignments"]}
    card = render_card(rep, nest)
    assert (
        f"fold assignments 1, 2, 3 (pooled AUC {auc[1]}, {auc[2]}, {auc[3]}), so those are not"
        " independent evidence" in card
    )
    assert f"assignments 4, 5 ({auc[4]}, {auc[5]}) had not been seen" in card


def test_write_model_card_writes_what_render_card_gives(tmp_path: Path) -> None:
    rep = json.loads((MODELS / "report_lung.json").read_text())
    write_model_card(tmp_path / "MODEL_CARD_lung.md", rep)
    assert (tmp_path / "MODEL_CARD_lung.md").read_text() == render_card(rep)
    assert (tmp_path / "DETAILS_lung.md").read_text() == render_details(rep)
    (tmp_path / "nested_lung.json").write_text("{broken")
    write_model_card(tmp_path / "MODEL_CARD_lung.md", rep)
    assert "`nested_lung.json` could not be read" in (tmp_path / "MODEL_CARD_lung.md").read_text()
