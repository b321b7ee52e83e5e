"""``auscultate estimators ...``: train, evaluate and score the sound-quality estimators.

Bad input prints one line ``error: ...`` to stderr and exits with code 2 (no traceback).
"""

from __future__ import annotations

import inspect
import json
import math
import sys
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any, cast

import typer

app = typer.Typer(
    help="Heart and lung sound-quality estimators: train (TPOT), evaluate on held-out patients, score WAVs.",
    no_args_is_help=True,
    add_completion=False,
)

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


class StructureOpt(StrEnum):
    heart = "heart"
    lung = "lung"


def _finite(v: Any) -> Any:
    """NaN/inf -> None, recursively, so that ``--json`` output is strict JSON."""
    if isinstance(v, float):
        return v if v == v and v not in (float("inf"), float("-inf")) else None
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_finite(x) for x in v]
    return v


def _fail(msg: str) -> None:
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(code=2)


SEED_MAX = 2**31 - 1


def _check_numbers(**named: tuple[float | int | None, float, float | None]) -> None:
    """``name=(value, lo, hi)``: fail unless value is None or a finite number in [lo, hi] (hi None: no bound)."""
    for name, (v, lo, hi) in named.items():
        if v is None:
            continue
        opt = "--" + name.replace("_", "-")
        if not math.isfinite(v) or v < lo or (hi is not None and v > hi):
            _fail(f"{opt} {v}: out of range; allowed {lo:g}..{'' if hi is None else f'{hi:g}'}")


def _check_folder(path: Path | None, opt: str) -> None:
    if path is not None and not path.is_dir():
        _fail(f"{opt} {path}: " + ("not a folder" if path.exists() else "does not exist") + "; give a folder")


def _check_out_folder(path: Path) -> None:
    from auscultate.checks import unwritable_dir

    problem = unwritable_dir(path, "--out")
    if problem is not None:
        _fail(problem)


def _check_train_options(opts: dict[str, Any]) -> None:
    from .train import SELECTION_RULES

    g = opts.get
    _check_numbers(generations=(g("generations"), 1, None), population=(g("population"), 2, None),
                   cv=(g("cv"), 2, None), max_time_mins=(g("max_time_mins"), 1e-3, None),
                   seed=(g("seed"), 0, SEED_MAX), n_degrade=(g("n_degrade"), 0, None), n_sim=(g("n_sim"), 0, None),
                   window_seconds=(g("window_seconds"), 0, None), nested_folds=(g("nested_folds"), 0, None))  # fmt: skip
    n_jobs = g("n_jobs")
    if n_jobs is not None and (n_jobs == 0 or n_jobs < -1):
        _fail(f"--n-jobs {n_jobs}: give a number of workers >= 1, or -1 for one per core")
    if g("nested_folds") == 1:
        _fail("need at least 2 outer folds for nested CV (--nested-folds 1; 0 trains instead)")
    selection = g("selection")
    if selection is not None and selection not in SELECTION_RULES:
        _fail(f"--selection {selection!r}: use one of {', '.join(SELECTION_RULES)}")
    data = g("data")
    if data is not None and not g("no_data") and not Path(data).is_dir():
        _fail(f"data folder {data} does not exist; pass --data <shared/data>")
    _check_folder(g("labeled"), "--labeled")
    out = g("out")
    if out is not None:
        _check_out_folder(Path(out))


def train(**opts: Any) -> None:
    """Train a quality estimator with TPOT and write the model, its report and model card."""
    from .nested import run_nested
    from .spec import NestedSpec, TrainSpec, options, to_argv
    from .train import run_train

    # every option is checked here, before the corpus is built and TPOT runs (minutes to hours)
    _check_train_options(opts)
    outer = opts.pop("nested_folds")
    if outer:
        nspec = NestedSpec(outer_folds=outer, **opts)
        rc = run_nested(nspec, "python -m auscultate.estimators.nested " + " ".join(to_argv(nspec)))
    else:
        spec = TrainSpec(**{o.name: opts[o.name] for o in options(TrainSpec)})
        rc = run_train(spec, "python -m auscultate.estimators.train " + " ".join(to_argv(spec)))
    if rc:
        raise typer.Exit(code=rc)


def _train_signature() -> inspect.Signature:
    """``train``'s options: every field of the training spec, the nested CV's fold assignments, and
    ``--nested-folds`` (0: train; K: the nested CV with K outer folds instead)."""
    from .spec import NestedSpec, typer_parameters

    nested_folds = inspect.Parameter(
        "nested_folds",
        inspect.Parameter.KEYWORD_ONLY,
        default=0,
        annotation=Annotated[
            int,
            typer.Option(
                help="instead of training, evaluate the whole procedure by nested patient-grouped CV with"
                " this many outer folds (TPOT rerun per fold; writes <out>/nested_<structure>.json, no model)"
            ),
        ],
    )
    return inspect.Signature([*typer_parameters(NestedSpec, skip=("outer_folds",)), nested_folds])


cast(Any, train).__signature__ = _train_signature()
app.command()(train)


@app.command()
def evaluate(
    structure: Annotated[StructureOpt, typer.Option(help="heart or lung")],
    data: Annotated[Path, typer.Option(help="data root in the shared/data layout")] = DEFAULT_DATA,
    model: Annotated[Path | None, typer.Option(help="model file (default: the committed one)")] = None,
    seed: Annotated[int, typer.Option(help="corpus/split seed (the model's training seed)")] = 0,
    n_degrade: Annotated[
        int | None, typer.Option(help="degraded copies per source crop (training default: 6 heart, 48 lung)")
    ] = None,
    all_patients: Annotated[
        bool, typer.Option(help="score every patient, not only the held-out split")
    ] = False,
    labeled: Annotated[
        Path | None,
        typer.Option(
            help="instead of --data, score every recording of a clinic's folder of WAVs with labels.csv"
            " (file,quality[,patient]; good = quality >= 0.5)"
        ),
    ] = None,
    json_out: Annotated[bool, typer.Option("--json", help="print the metrics as JSON")] = False,
) -> None:
    """Evaluate a model on the held-out patients (AUC, 4 s crops, degradation MAE, reliability, sim),
    with 95 % patient-clustered bootstrap intervals of the AUCs and the MAE.

    With the training seed and defaults this rebuilds the training run's corpus, so the held-out rows
    are the ones in the model card. With ``--labeled`` it scores a clinic's own rated recordings instead
    (AUC of good vs poor, MAE and Spearman against the ratings, reliability).
    """
    import numpy as np

    from .core import load_default, load_model
    from .corpus import build_corpus, labeled_samples, split_groups
    from .evaluate import INTERVAL_KEYS, bootstrap_intervals, evaluate_predictions, sim_sweep_spearman

    _check_numbers(seed=(seed, 0, SEED_MAX), n_degrade=(n_degrade, 0, None))
    _check_folder(labeled, "--labeled")
    try:
        est = load_model(model) if model is not None else load_default(structure.value)  # type: ignore[arg-type]
        if labeled is not None:
            chosen = labeled_samples(labeled)
            sim_mod: Any = None
        else:
            if not data.is_dir():
                _fail(f"data folder {data} does not exist; pass --data <shared/data> or --labeled <folder>")
            try:
                import importlib

                sim_mod = importlib.import_module("auscultate.adapters.sim.sound")
            except ImportError:
                sim_mod = None
            nd = n_degrade if n_degrade is not None else (6 if structure.value == "heart" else 48)
            samples = build_corpus(structure.value, data, seed=seed, n_degrade=nd, sim_module=sim_mod)  # type: ignore[arg-type]
            test = split_groups([s.group for s in samples], 0.25, seed)
            chosen = samples if all_patients else [s for s in samples if s.group in test]
        scores = [est.score(s.audio, s.rate) for s in chosen]
        pred = np.array([sc.quality for sc in scores])
        res = evaluate_predictions(chosen, pred, [bool(sc.flags) for sc in scores])
        keys = ("auc_real", "mae_real", "spearman_real") if labeled is not None else INTERVAL_KEYS
        res["intervals"] = bootstrap_intervals(chosen, pred, keys=keys, seed=seed)
        if sim_mod is not None:
            res.update(sim_sweep_spearman(lambda a, r: est.score(a, r).quality, structure.value, sim_mod))
    except ValueError as exc:
        _fail(str(exc))
        return
    if json_out:
        typer.echo(json.dumps(_finite(res), default=str))
        return
    from rich.console import Console
    from rich.table import Table

    who = f"{labeled}" if labeled is not None else ("all" if all_patients else "held-out") + " patients"
    t = Table(title=f"{structure.value} estimator, {who}")
    t.add_column("metric")
    t.add_column("value", justify="right")
    t.add_column("95 % interval (patients resampled)", justify="right")
    for k, v in res.items():
        if isinstance(v, list | dict):
            continue
        ci = res["intervals"].get(k)
        t.add_row(
            k,
            "n/a" if v is None else (f"{v:.4f}" if isinstance(v, float) else str(v)),
            f"{ci['lo']:.4f} - {ci['hi']:.4f} ({ci['n_groups']} patients)" if ci else "",
        )
    Console().print(t)
    if res.get("reliability"):
        r = Table(title="reliability on real labels")
        for c in ("score bin", "n", "mean score", "share good"):
            r.add_column(c, justify="right")
        for row in res["reliability"]:
            r.add_row(
                f"{row['lo']:.1f}-{row['hi']:.1f}",
                str(row["n"]),
                f"{row['mean_score']:.3f}",
                f"{row['frac_good']:.3f}",
            )
        Console().print(r)


@app.command()
def score(
    files: Annotated[list[Path], typer.Argument(help="WAV files to score")],
    structure: Annotated[StructureOpt, typer.Option(help="heart or lung")],
    model: Annotated[Path | None, typer.Option(help="model file (default: the committed one)")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="one JSON object per line")] = False,
) -> None:
    """Score recordings: quality in [0, 1] and flags (silent, clipped, too_short); with ``--json`` also
    each window's score when the model scores by windows (the heart model: 3 s windows)."""
    from .audio import read_wav
    from .core import load_default, load_model

    try:
        est = load_model(model) if model is not None else load_default(structure.value)  # type: ignore[arg-type]
        results = []
        for f in files:
            x, rate = read_wav(f)
            results.append((f, est.score(x, rate)))
    except ValueError as exc:
        _fail(str(exc))
        return
    for f, s in results:
        if json_out:
            sys.stdout.write(
                json.dumps(
                    {
                        "file": str(f),
                        "quality": round(s.quality, 4),
                        "flags": list(s.flags),
                        "windows": [round(w, 4) for w in s.windows],
                    }
                )
                + "\n"
            )
        else:
            flag = f"  [{', '.join(s.flags)}]" if s.flags else ""
            typer.echo(f"{s.quality:.3f}  {f}{flag}")


if __name__ == "__main__":
    app()
