"""The training options, written once: :class:`TrainSpec` (and :class:`NestedSpec` for the nested CV).

:func:`auscultate.estimators.train.train` and :func:`auscultate.estimators.nested.nested_cv` take a spec;
both ``python -m`` entry points (:func:`build_parser`) and the ``auscultate estimators train`` command
(:func:`typer_parameters`) are generated from the spec's fields: name, type, default and the ``help``
of the field's metadata. Adding an option is one field here.

Some defaults depend on the structure (``None`` in the field: the structure's default); the properties
(:attr:`TrainSpec.degrade_copies`, :attr:`~TrainSpec.selection_rule`, :meth:`~TrainSpec.window_rule`, ...)
give the values a run uses. :func:`to_argv` writes a spec back as the ``python -m`` command line that
makes it, which reports record.
"""

from __future__ import annotations

import argparse
import inspect
import types
import typing
from collections.abc import Sequence
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path
from typing import Annotated, Any, Literal, get_args, get_origin, get_type_hints

from auscultate.logs.vocabulary import Structure

from .core import MODELS_DIR, WindowRule

__all__ = [
    "DEFAULT_DATA",
    "SELECTION_RULES",
    "NestedSpec",
    "Option",
    "TrainSpec",
    "build_parser",
    "options",
    "spec_from_args",
    "to_argv",
    "typer_parameters",
]

Features = Literal["all", "detectors"]
Selection = Literal["average", "inner-cv"]

SELECTION_RULES: tuple[str, ...] = get_args(Selection)
"""The model-selection rules (:func:`auscultate.estimators.train.select_model`). ``average``: the
unweighted mean of all the best families' pipelines, fixed in advance. ``inner-cv``: the candidate that
the training patients' inner CV scores best (real-label AUC within a tolerance of the lowest MAE; the
lowest MAE without real labels)."""

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
"""The data bundle beside the repository (``../shared/data``)."""

PAPER_BUDGET = {"generations": 100, "population": 100, "max_time_mins": 24 * 60.0}
"""What ``--paper-budget`` sets: the paper's TPOT budget (and a day's time limit)."""


def _opt(default: Any, help: str) -> Any:
    return field(default=default, metadata={"help": help})


@dataclass(frozen=True)
class TrainSpec:
    """The options of one training run (:func:`auscultate.estimators.train.train`)."""

    structure: Structure = field(metadata={"help": "heart or lung"})
    data: Path = _opt(DEFAULT_DATA, "data root in the shared/data layout")
    out: Path = _opt(MODELS_DIR, "output folder for <structure>.joblib, its report and model card")
    generations: int = _opt(5, "TPOT generations")
    population: int = _opt(20, "TPOT population size")
    cv: int = _opt(4, "TPOT's inner patient-grouped CV folds")
    max_time_mins: float = _opt(6.0, "TPOT's overall time limit in minutes")
    n_jobs: int = _opt(1, "TPOT workers")
    seed: int = _opt(0, "seed of the corpus, the patient split and the search")
    n_degrade: int | None = _opt(None, "degraded copies per source crop (6 heart, 48 lung)")
    n_augment: int | None = _opt(
        None, "training-only recoloured degraded copies per source crop (0 heart, 96 lung)"
    )
    cv_folds: int = _opt(5, "patient-grouped CV folds for the report")
    test_fraction: float = _opt(0.25, "share of each dataset's patients held out (0.25, the paper's)")
    window_seconds: float | None = _opt(
        None, "score a recording by windows this long (3 heart; 0 = whole recordings, lung's default)"
    )
    window_hop: float | None = _opt(None, "seconds between window starts (= window)")
    window_quantile: float = _opt(0.25, "quantile of the window scores (0.25)")
    features: Features | None = _opt(
        None,
        "model inputs: all features, or the level detectors only (default: all heart, detectors lung)",
    )
    families: int = _opt(
        4,
        "choose among the best pipelines of this many regressor families TPOT found, and their"
        " averages (1: TPOT's own pick)",
    )
    selection: Selection | None = _opt(
        None,
        "how to choose among them: 'average' (the mean of all, heart default) or 'inner-cv' (the best by"
        " the training patients' inner CV, lung default)",
    )
    n_sim: int = _opt(150, "simulator recordings")
    max_sources: int | None = _opt(None, "cap the clean degradation sources (quick runs)")
    max_real: int | None = _opt(None, "cap recordings per real dataset (quick runs)")
    no_data: bool = _opt(False, "use only --labeled and the simulator")
    labeled: Path | None = _opt(None, "folder with WAVs + labels.csv (file,quality)")
    sim_module: str = _opt(
        "auscultate.adapters.sim.sound", "module with synthesize/force_factor; '' for none"
    )
    paper_budget: bool = _opt(False, "generations 100, population 100 (the paper's)")

    def __post_init__(self) -> None:
        if self.paper_budget:  # the flag sets the budget it names
            for k, v in PAPER_BUDGET.items():
                object.__setattr__(self, k, type(getattr(self, k))(v))

    @property
    def data_root(self) -> Path | None:
        """The data bundle, or None with ``no_data``."""
        return None if self.no_data else Path(self.data)

    @property
    def degrade_copies(self) -> int:
        return self.n_degrade if self.n_degrade is not None else (6 if self.structure == "heart" else 48)

    @property
    def augment_copies(self) -> int:
        return self.n_augment if self.n_augment is not None else (0 if self.structure == "heart" else 96)

    @property
    def feature_set(self) -> str:
        return self.features or ("all" if self.structure == "heart" else "detectors")

    @property
    def selection_rule(self) -> str:
        return self.selection or ("average" if self.structure == "heart" else "inner-cv")

    @property
    def sim(self) -> str | None:
        """The simulator's module name, or None for none."""
        return self.sim_module or None

    def window_rule(self) -> WindowRule | None:
        """The window rule asked for (heart default 3 s, lung none); a bad rule raises ``ValueError``
        with what was wrong."""
        wsec = (
            self.window_seconds
            if self.window_seconds is not None
            else (3.0 if self.structure == "heart" else 0.0)
        )
        if wsec <= 0:
            return None
        return WindowRule(
            wsec, self.window_hop if self.window_hop is not None else wsec, self.window_quantile
        )

    def budget(self) -> dict[str, Any]:
        """The search budget as reports record it."""
        return {
            "generations": self.generations,
            "population": self.population,
            "cv": self.cv,
            "max_time_mins": self.max_time_mins,
            "families": self.families,
            "selection": self.selection_rule,
        }


@dataclass(frozen=True)
class NestedSpec(TrainSpec):
    """A nested CV of the training procedure (:func:`auscultate.estimators.nested.nested_cv`)."""

    outer_folds: int = _opt(5, "patient-grouped outer folds (5)")
    first_assignment: int = _opt(0, "start at this fold assignment (0: seed+1, the training report's first)")
    assignments: int = _opt(
        1,
        "fold assignments (seeds seed+1, seed+2, ...: the training report's); each costs outer-folds TPOT runs",
    )


REQUIRED: Any = MISSING


@dataclass(frozen=True)
class Option:
    """One spec field as a command-line option."""

    name: str
    kind: type  # int, float, str, Path or bool (a flag)
    optional: bool  # None allowed (the structure's default)
    default: Any  # REQUIRED when the option must be given
    help: str
    choices: tuple[str, ...] | None = None
    hint: Any = None  # the field's type as written (``Literal[...] | None``, ...)

    @property
    def flag(self) -> str:
        return "--" + self.name.replace("_", "-")

    @property
    def required(self) -> bool:
        return self.default is REQUIRED


def options(cls: type[TrainSpec]) -> list[Option]:
    """The fields of a spec class as options, in field order."""
    hints = get_type_hints(cls)
    out = []
    for f in fields(cls):
        t: Any = hints[f.name]
        optional = False
        if get_origin(t) in (types.UnionType, typing.Union):
            args = [a for a in get_args(t) if a is not type(None)]
            optional = len(args) < len(get_args(t))
            (t,) = args
        choices = None
        if get_origin(t) is Literal:
            choices, t = tuple(str(a) for a in get_args(t)), str
        text = str(f.metadata.get("help", ""))
        out.append(Option(f.name, t, optional, f.default, text, choices, hints[f.name]))
    return out


def build_parser(cls: type[TrainSpec], prog: str, description: str) -> argparse.ArgumentParser:
    """An ``argparse`` parser with one option per field of ``cls`` (flags for the bool ones)."""
    p = argparse.ArgumentParser(prog=prog, description=description)
    for o in options(cls):
        text = o.help.replace("%", "%%")
        if o.kind is bool:
            p.add_argument(o.flag, action="store_true", help=text)
        else:
            p.add_argument(
                o.flag,
                type=o.kind,
                choices=o.choices,
                required=o.required,
                default=None if o.required else o.default,
                help=text,
            )
    return p


def spec_from_args(cls: type[TrainSpec], args: argparse.Namespace) -> Any:
    """The spec ``cls`` of parsed options (:func:`build_parser`)."""
    return cls(**{o.name: getattr(args, o.name) for o in options(cls)})


def to_argv(spec: TrainSpec, always: Sequence[str] = ("structure", "data", "out")) -> list[str]:
    """The options that make ``spec`` (``always`` ones, and every one not at its default)."""
    out: list[str] = []
    for o in options(type(spec)):
        v = getattr(spec, o.name)
        if o.name not in always and not o.required and v == o.default:
            continue
        if o.kind is bool:
            out += [o.flag] if v else []
        elif v is not None:
            out += [o.flag, str(v)]
    return out


def typer_parameters(cls: type[TrainSpec], skip: Sequence[str] = ()) -> list[inspect.Parameter]:
    """The fields of ``cls`` as keyword parameters of a typer command (``Annotated`` with
    ``typer.Option``), for a command function whose ``__signature__`` they make."""
    import typer

    params = []
    for o in options(cls):
        if o.name in skip:
            continue
        decls = (o.flag,) if o.kind is bool else ()  # a flag without a --no- twin, as argparse's
        info = typer.Option(*decls, help=o.help, show_default=not o.optional)
        params.append(
            inspect.Parameter(
                o.name,
                inspect.Parameter.KEYWORD_ONLY,
                default=inspect.Parameter.empty if o.required else o.default,
                annotation=Annotated[o.hint, info],
            )
        )
    return params
