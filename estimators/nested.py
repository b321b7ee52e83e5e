"""Nested patient-grouped cross-validation of the whole training procedure.

::

    python -m auscultate.estimators.nested --structure heart --data ../shared/data --out estimators/models/ \\
        --generations 8 --population 16 --cv 4 --max-time-mins 15 --seed 0

:func:`auscultate.estimators.train.train` searches (TPOT), selects (:func:`auscultate.estimators.train.select_model`) and fits
on the training patients of one 25 % split, and its ``group_cv`` then refits *that* chosen pipeline on
other folds: the pipeline's design has seen most of the patients those folds score. Here every step of
the procedure, TPOT's search, the choice among its families and the final fit, runs again inside each
outer fold, on that fold's training patients only (:func:`auscultate.estimators.train.fit_procedure`); the
held-out patients are scored as the run time scores them (windows included). Every real recording is
then scored by a model whose whole making never saw its patient, and the pooled figures cover all of
them, not the 44 recordings of one split.

The outer folds are the first fold assignment of the training report's ``group_cv`` (seed + 1), so the
two can be compared fold by fold. Writes ``<out>/nested_<structure>.json``; the model card shows it
(:mod:`auscultate.estimators.card`). No model is saved. Cost: about one TPOT budget per outer fold.

TPOT runs on one core (``--n-jobs 1``), so on a machine with more, run fold assignments side by side
(``--first-assignment 0 --assignments 1`` into one folder, ``--first-assignment 1 --assignments 1``
into another) and merge them: ``python -m auscultate.estimators.nested merge OUT.json A/nested_heart.json
B/nested_heart.json`` (:func:`merge`) gives the report one ``--assignments 2`` run would have given.
"""

from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from .core import WindowRule
from .corpus import Sample, dataset_folds
from .evaluate import CV_KEYS, REPEATED_KEYS, bootstrap_intervals, evaluate_predictions, predict_scores
from .features import FEATURE_NAMES, LUNG_DETECTORS
from .provenance import SETTINGS, data_hashes, matches, package_versions
from .spec import NestedSpec, build_parser, spec_from_args
from .train import TrainError, check_arguments, fit_procedure, prepare_corpus, tpot_notices_silenced

__all__ = ["nested_cv", "merge", "matches", "main", "run_nested", "SETTINGS", "HEADER_KEYS"]


def nested_cv(spec: NestedSpec, *, command: str = "", progress: bool = True) -> dict[str, Any]:
    """Run the nested CV (module docstring) of the procedure ``spec`` gives and return its report (no
    file written); ``command`` is recorded in it."""
    structure, data_root, seed = spec.structure, spec.data_root, spec.seed
    outer_folds, assignments, first_assignment = spec.outer_folds, spec.assignments, spec.first_assignment
    features, windows = spec.feature_set, spec.window_rule()
    check_arguments(structure, data_root, features, spec.selection_rule)
    if outer_folds < 2:
        raise TrainError(f"need at least 2 outer folds, got {outer_folds}")
    if assignments < 1 or first_assignment < 0:
        raise TrainError(
            f"need assignments >= 1 and first assignment >= 0, got {assignments}, {first_assignment}"
        )
    from rich.progress import Progress
    from sklearn.base import clone

    sim_mod = importlib.import_module(spec.sim) if spec.sim else None
    samples, X, flagged, win = prepare_corpus(spec, sim_mod, windows, progress)
    groups = [s.group for s in samples]
    augmented = np.array([s.kind == "augmented" for s in samples])
    y = np.array([s.quality for s in samples])
    cols = [FEATURE_NAMES.index(n) for n in (FEATURE_NAMES if features == "all" else LUNG_DETECTORS)]
    runs: list[dict[str, Any]] = []
    with Progress(disable=not progress) as bar:
        task = bar.add_task(f"nested CV ({structure}): outer folds", total=outer_folds * assignments)
        for r in range(assignments):
            fold_seed = seed + 1 + first_assignment + r
            folds = dataset_folds(groups, outer_folds, fold_seed)
            oof = np.full(len(samples), np.nan)
            coof: np.ndarray | None = None
            per_fold: list[dict[str, Any]] = []
            for f in range(outer_folds):
                te = (folds == f) & ~augmented
                if not te.any():
                    bar.advance(task)
                    continue
                pipe, selection, _ = fit_procedure(
                    samples, X, flagged, folds != f, spec=spec, keep_table=True
                )
                table = selection.pop("table", [])
                idx = np.nonzero(te)[0]
                widx = [win[int(i)] for i in idx] if win is not None else None
                oof[idx] = predict_scores(pipe, X[idx], flagged[idx], widx, windows)
                res = evaluate_predictions([samples[int(i)] for i in idx], oof[idx], flagged[idx])
                # every candidate the selection weighed, fitted as the chosen one was and scored on the
                # same held-out rows: what another selection rule would have given (no TPOT rerun)
                fit_rows = (folds != f) & ~flagged & np.isfinite(y)
                cands = selection.get("candidates") or []
                with tpot_notices_silenced():
                    members = (
                        [clone(m["pipeline"]).fit(X[fit_rows][:, cols], y[fit_rows]) for m in table]
                        if cands
                        else []
                    )
                if coof is None and cands:
                    coof = np.full((len(cands), len(samples)), np.nan)
                for c, cand in enumerate(cands):
                    if coof is not None and c < coof.shape[0]:
                        coof[c, idx] = _predict_mean(
                            [members[k] for k in cand["members"]],
                            X[idx][:, cols],
                            flagged[idx],
                            widx,
                            cols,
                            windows,
                        )
                per_fold.append(
                    {
                        "fold": f,
                        "test_groups": sorted({groups[int(i)] for i in idx}),
                        "chosen": selection.get("chosen"),
                        "tpot_generations_reached": selection.get("tpot_generations_reached"),
                        "tpot_clock_bound": selection.get("tpot_clock_bound"),
                        "pipeline": repr(pipe),
                        "candidates": [
                            {
                                "families": c.get("families"),
                                "inner_mae": c.get("mae"),
                                "inner_auc": c.get("auc"),
                            }
                            for c in cands
                        ],
                        **{k: res.get(k) for k in CV_KEYS},
                    }
                )
                bar.advance(task)
            done = np.nonzero(np.isfinite(oof))[0]
            pooled = evaluate_predictions([samples[int(i)] for i in done], oof[done], flagged[done])
            runs.append(
                {
                    "fold_seed": fold_seed,
                    "folds": per_fold,
                    "pooled": {k: v for k, v in pooled.items() if not isinstance(v, list)},
                    "pooled_reliability": pooled.get("reliability", []),
                    "pooled_intervals": bootstrap_intervals(
                        [samples[int(i)] for i in done], oof[done], seed=seed
                    ),
                    "candidates_pooled": _candidates_pooled(samples, coof, flagged),
                }
            )
    header: dict[str, Any] = {
        "structure": structure,
        "outer_folds": outer_folds,
        "seed": seed,
        "n_degrade": spec.degrade_copies,
        "n_augment": spec.augment_copies,
        "n_sim": spec.n_sim,
        "features": features,
        "families": spec.families,
        "windows": windows.as_dict() if windows is not None else None,
        "budget": spec.budget(),
        "versions": package_versions(),
        "data_hashes": data_hashes(data_root) if data_root is not None else {},
        "command": command,
    }
    return _summarize(header, runs)


HEADER_KEYS = (
    "structure",
    "outer_folds",
    "seed",
    "n_degrade",
    "n_augment",
    "n_sim",
    "features",
    "families",
    "windows",
    "budget",
    "versions",
    "data_hashes",
)
"""What every part of a :func:`merge` must share: the same procedure, data and packages."""


def _summarize(header: dict[str, Any], runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The report: ``header`` (settings, command), the first assignment's figures at the top level, every
    assignment under ``assignments`` and the spread of their pooled figures under ``repeated``."""
    first = runs[0]
    summary: dict[str, Any] = {
        "structure": header["structure"],
        "outer_folds": header["outer_folds"],
        **first,
        "assignments": runs,
        **{k: v for k, v in header.items() if k not in ("structure", "outer_folds")},
    }
    for key in REPEATED_KEYS:
        vals = [fr[key] for fr in first["folds"] if fr.get(key) is not None]
        summary[f"{key}_mean"] = float(np.mean(vals)) if vals else None
    summary["repeated"] = {
        "n": len(runs),
        **{
            key: {
                "mean": float(np.mean([a["pooled"][key] for a in runs])),
                "std": float(np.std([a["pooled"][key] for a in runs])),
                "values": [a["pooled"][key] for a in runs],
            }
            for key in REPEATED_KEYS
            if all(a["pooled"].get(key) is not None for a in runs)
        },
    }
    return summary


def merge(parts: list[dict[str, Any]], command: str = "") -> dict[str, Any]:
    """One report from nested reports of other fold assignments of the same procedure (for instance
    ``--first-assignment 0`` and ``--first-assignment 1`` run side by side, one per core), as if one run
    with ``--assignments`` covering them all had made it: assignments in fold-seed order.

    Raises :class:`TrainError` when a part is not a nested report, when the parts differ in a
    :data:`HEADER_KEYS` setting, or when two parts ran the same fold assignment."""
    if not parts:
        raise TrainError("nothing to merge: give at least one nested report")
    for i, part in enumerate(parts):
        missing = [k for k in (*HEADER_KEYS, "assignments") if k not in part]
        if missing:
            raise TrainError(f"part {i + 1} is not a nested CV report (it lacks {', '.join(missing)})")
    for i, part in enumerate(parts[1:], start=2):
        diff = [k for k in HEADER_KEYS if part[k] != parts[0][k]]
        if diff:
            raise TrainError(
                f"part {i} was made with other settings than part 1 (they differ in: {', '.join(diff)});"
                " rerun it with the same command and another --first-assignment"
            )
    runs = sorted((a for part in parts for a in part["assignments"]), key=lambda a: a["fold_seed"])
    seeds = [a["fold_seed"] for a in runs]
    if len(set(seeds)) != len(seeds):
        raise TrainError(f"two parts ran the same fold assignment (fold seeds {seeds}); merge distinct ones")
    cmds = " && ".join(str(part.get("command", "")) for part in parts)
    header = {k: parts[0][k] for k in HEADER_KEYS}
    header["command"] = f"{cmds} && {command}" if command else cmds
    return _summarize(header, runs)


def _predict_mean(
    members: list[Any],
    Xc: np.ndarray,
    flagged: np.ndarray,
    windows: list[np.ndarray | None] | None,
    cols: list[int],
    rule: WindowRule | None,
) -> np.ndarray:
    """Scores of the unweighted average of fitted ``members`` (as a ``VotingRegressor`` of them), on
    column-selected rows ``Xc`` or, with a rule, on each row's window rows (full columns, selected here)."""

    class _Mean:
        def predict(self, A: np.ndarray) -> np.ndarray:
            return np.mean([np.asarray(m.predict(A), dtype=float) for m in members], axis=0)

    wsel = [np.asarray(w)[:, cols] for w in windows] if windows is not None else None  # type: ignore[union-attr]
    return predict_scores(_Mean(), Xc, flagged, wsel, rule)


def _candidates_pooled(
    samples: list[Sample], coof: np.ndarray | None, flagged: np.ndarray
) -> list[dict[str, Any]]:
    """Pooled metrics of each candidate position (same member indices in every fold)."""
    out: list[dict[str, Any]] = []
    if coof is None:
        return out
    n = coof.shape[0]
    k = (n + 1) // 2  # select_model's candidates: k single families, then the best 2..k averaged
    labels = [f"family {i + 1} of TPOT's best" for i in range(k)] + [
        f"best {j} averaged" for j in range(2, k + 1)
    ]
    for c, row in enumerate(coof):
        done = np.nonzero(np.isfinite(row))[0]
        if not done.size:
            continue
        res = evaluate_predictions([samples[int(i)] for i in done], row[done], flagged[done])
        out.append(
            {"candidate": labels[c] if c < len(labels) else str(c), **{k: res.get(k) for k in REPEATED_KEYS}}
        )
    return out


def merge_main(argv: list[str]) -> int:
    """``python -m auscultate.estimators.nested merge OUT.json PART.json PART.json ...`` (:func:`merge`)."""
    import argparse

    p = argparse.ArgumentParser(
        prog="python -m auscultate.estimators.nested merge",
        description="Merge nested CV reports of distinct fold assignments of the same procedure into one.",
    )
    p.add_argument(
        "out", type=Path, help="the merged report to write (e.g. estimators/models/nested_heart.json)"
    )
    p.add_argument("parts", type=Path, nargs="+", help="nested reports, each of other fold assignments")
    args = p.parse_args(argv)
    try:
        parts = []
        for f in args.parts:
            try:
                parts.append(json.loads(f.read_text()))
            except (OSError, ValueError) as exc:
                raise TrainError(f"cannot read {f} as a nested report: {exc}") from exc
        cmd = "python -m auscultate.estimators.nested merge " + " ".join(argv)
        rep = merge(parts, command=cmd)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    _write(rep, args.out)
    print(json.dumps(rep["repeated"], indent=1))
    print(f"wrote {args.out} ({rep['repeated']['n']} fold assignments)", file=sys.stderr)
    return 0


def _write(rep: dict[str, Any], out: Path) -> None:
    """Write a nested report as JSON (its folder made if needed)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rep, indent=1, default=str))


def run_nested(spec: NestedSpec, command: str, *, progress: bool = True) -> int:
    """Run the nested CV (:func:`nested_cv`) and write ``<out>/nested_<structure>.json``; a bad option is
    one line ``error: ...`` on stderr and exit code 2, nothing written."""
    try:
        rep = nested_cv(spec, command=command, progress=progress)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = Path(spec.out) / f"nested_{spec.structure}.json"
    _write(rep, out)
    print(json.dumps({k: v for k, v in rep["pooled"].items() if not isinstance(v, dict)}, indent=1))
    print(f"wrote {out}", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["merge"]:
        return merge_main(argv[1:])
    prog = "python -m auscultate.estimators.nested"
    args = build_parser(NestedSpec, prog, (__doc__ or "").split("\n")[0]).parse_args(argv)
    return run_nested(spec_from_args(NestedSpec, args), f"{prog} " + " ".join(argv))


if __name__ == "__main__":
    raise SystemExit(main())
