"""Train a heart or lung quality estimator with TPOT, evaluate it on held-out patients, save it.

One command makes a committed default model and its card::

    python -m auscultate.estimators.train --structure heart --data ../shared/data --out estimators/models/

Steps: build the corpus (:mod:`auscultate.estimators.corpus`), featurise every sample with the run-time code path
(:func:`auscultate.estimators.core.featurize`), split by patient (25 % of patients per dataset held out, the
paper's 25 % test split), run ``TPOTRegressor`` (scikit-learn scalers + regressors only, so the saved
``fitted_pipeline_`` loads without TPOT) with patient-grouped inner CV folds, then evaluate on the
held-out patients beside two baselines fitted on the same rows (a constant predictor and
``StandardScaler + RidgeCV``), with permutation feature importance. The paper's budget is
``--generations 100 --population 100``; the default budget here is small enough for ~10 min on 2 cores.

TPOT is imported only inside :func:`fit_tpot` (its import makes a network update check) and it runs
on a loopback dask client (see PITFALLS.md).
"""

from __future__ import annotations

import contextlib
import importlib
import json
import math
import sys
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .card import write_model_card
from .core import QualityEstimator, WindowRule, featurize, featurize_windows, save_model
from .corpus import Sample, build_corpus, dataset_folds, split_groups
from .evaluate import (
    CV_KEYS,
    REPEATED_KEYS,
    bootstrap_intervals,
    evaluate_predictions,
    predict_scores,
    sim_sweep_spearman,
)
from .features import FEATURE_NAMES, LUNG_DETECTORS
from .provenance import data_hashes, package_versions
from .spec import SELECTION_RULES, Structure, TrainSpec, build_parser, spec_from_args

__all__ = [
    "TrainError",
    "check_arguments",
    "featurize_samples",
    "fit_procedure",
    "fit_tpot",
    "tpot_notices_silenced",
    "group_cv",
    "prepare_corpus",
    "run_train",
    "train",
    "main",
    "REGRESSORS",
    "SCALERS",
]

REGRESSORS = (
    "ExtraTreesRegressor",
    "RandomForestRegressor",
    "HistGradientBoostingRegressor",
    "GradientBoostingRegressor",
    "KNeighborsRegressor",
    "LinearSVR",
    "ElasticNetCV",
    "RidgeCV",
    "DecisionTreeRegressor",
    "AdaBoostRegressor",
    "MLPRegressor",
)
"""TPOT search space regressors: scikit-learn only (no xgboost/lightgbm/TPOT built-ins in the file)."""
SCALERS = ("StandardScaler", "RobustScaler", "MinMaxScaler", "MaxAbsScaler")


class TrainError(ValueError):
    """Training cannot run as asked (no data, bad budget, ...)."""


def featurize_samples(
    samples: Sequence[Sample], structure: Structure, progress: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """``(X, flagged)``: features of every sample and whether the run-time code flags it unusable."""
    from rich.progress import Progress

    X = np.zeros((len(samples), len(FEATURE_NAMES)))
    flagged = np.zeros(len(samples), dtype=bool)
    with Progress(transient=True, disable=not progress) as bar:
        task = bar.add_task(f"features ({structure})", total=len(samples))
        for i, s in enumerate(samples):
            f, flags = featurize(s.audio, s.rate, structure)
            X[i] = f
            flagged[i] = bool(flags)
            bar.advance(task)
    return X, flagged


def featurize_sample_windows(
    samples: Sequence[Sample], structure: Structure, rule: WindowRule, progress: bool = True
) -> list[np.ndarray | None]:
    """Per sample, its window feature rows (:func:`auscultate.estimators.core.featurize_windows`), ``None`` for
    ``augmented`` copies (never scored)."""
    from rich.progress import Progress

    out: list[np.ndarray | None] = []
    with Progress(transient=True, disable=not progress) as bar:
        task = bar.add_task(f"window features ({structure})", total=len(samples))
        for s in samples:
            out.append(
                None if s.kind == "augmented" else featurize_windows(s.audio, s.rate, structure, rule)[0]
            )
            bar.advance(task)
    return out


@contextlib.contextmanager
def tpot_notices_silenced() -> Iterator[None]:
    """Ignore TPOT 1.1's own notices while it searches and its pipelines are refit: none is the user's to
    act on. Both limits are set on purpose (the generations reached are recorded); the `friedman_mse`
    criterion its search space gives the forests, and its positional pandas calls, are deprecations
    inside TPOT. Everything else (convergence warnings included) still shows."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Both generations and max_time_mins are set")
        warnings.filterwarnings("ignore", message='Value `"friedman_mse"` for `criterion`')
        warnings.filterwarnings("ignore", message="Starting with pandas version 4.0")
        warnings.filterwarnings("ignore", message="The inplace keyword in DataFrame.reset_index")
        yield


def fit_tpot(
    X: np.ndarray,
    y: np.ndarray,
    groups: Sequence[str],
    generations: int,
    population: int,
    cv: int,
    max_time_mins: float,
    n_jobs: int,
    seed: int,
    good: Sequence[bool | None] | None = None,
    families: int = 4,
    mae_tol: float = 0.05,
    keep_table: bool = False,
    selection_rule: str = "inner-cv",
) -> tuple[Any, dict[str, Any]]:
    """Run ``TPOTRegressor`` (MAE objective), then choose the model by :func:`select_model`.

    Returns the fitted model (a scikit-learn ``Pipeline``, or a ``VotingRegressor`` of several) and the
    selection record. ``good``: per row, the real good/poor label (None for rows without one: degraded,
    simulated); with ``families=1`` TPOT's own pick is returned unchanged.
    """
    if generations < 1 or population < 2 or cv < 2:
        raise TrainError("need generations >= 1, population >= 2 and cv >= 2")
    from dask.distributed import Client, LocalCluster
    from sklearn.model_selection import PredefinedSplit
    from tpot import TPOTRegressor
    from tpot.config import get_search_space
    from tpot.search_spaces.pipelines import SequentialPipeline

    space = SequentialPipeline(
        search_spaces=[
            get_search_space(list(SCALERS), random_state=seed),
            get_search_space(list(REGRESSORS), random_state=seed, n_samples=len(y), n_features=X.shape[1]),
        ]
    )
    # whole patients per fold, dealt round-robin per dataset: with 4 ICBHI training patients and cv=4
    # the inner CV is leave-one-patient-out, like the evaluation
    fold_ids = dataset_folds(groups, cv, seed)
    cluster = LocalCluster(
        n_workers=n_jobs,
        threads_per_worker=1,
        processes=False,
        dashboard_address="127.0.0.1:0",
        worker_dashboard_address="127.0.0.1:0",
    )
    client = Client(cluster)
    try:
        est = TPOTRegressor(
            search_space=space,
            scorers=["neg_mean_absolute_error"],
            scorers_weights=[1],
            cv=PredefinedSplit(fold_ids),
            generations=generations,
            population_size=population,
            max_time_mins=max_time_mins,
            max_eval_time_mins=max(1.0, max_time_mins / 4),
            n_jobs=n_jobs,
            random_state=seed,
            client=client,
            verbose=0,
        )
        with tpot_notices_silenced():
            est.fit(X, y)
        pipe = est.fitted_pipeline_
        table = _family_table(est.evaluated_individuals, est.objective_names[0], families)
        search = search_record(est.evaluated_individuals, est.objective_names[0])
    finally:
        client.close()
        cluster.close()
    if families > 1 and len(table) > 1:
        with tpot_notices_silenced():
            pipe, record = select_model(table, X, y, fold_ids, good, mae_tol, selection_rule)
    else:
        record = {"rule": "TPOT's pick (one family)", "chosen": repr(pipe), "candidates": []}
    if keep_table:  # the unfitted family pipelines themselves (not JSON): for estimators.nested
        record["table"] = table
    # whether the clock shaped the search: fewer generations than asked, pipelines the overall limit
    # left unevaluated or a per-pipeline timeout each make the result depend on the machine's speed
    record.update(search)
    record["tpot_generations_asked"] = generations
    record["tpot_clock_bound"] = bool(
        search["tpot_generations_reached"] < generations
        or search["tpot_unevaluated_by_clock"]
        or search["tpot_eval_timeouts"]
    )
    members = (
        pipe.estimators_ if hasattr(pipe, "estimators_") and isinstance(pipe.estimators_, list) else [pipe]
    )
    for m in members:
        for _, step in getattr(m, "steps", [("model", m)]):
            if type(step).__module__.split(".")[0] == "tpot":
                raise TrainError(
                    f"TPOT returned a TPOT-specific step {type(step).__name__}; it would need TPOT to load"
                )
    return pipe, record


def search_record(evaluated: Any, objective: str) -> dict[str, int]:
    """What TPOT's search did, from ``evaluated_individuals``: the generations it started (the initial
    population counts as the first), the pipelines its overall ``max_time_mins`` left unevaluated (no
    score and no error: TPOT cancels whatever is still running when the limit passes, even mid-way
    through the last generation), and those its per-pipeline ``max_eval_time_mins`` stopped
    (``TIMEOUT``). Any of the last two means the machine's speed chose part of the search."""
    out = {"tpot_generations_reached": 0, "tpot_unevaluated_by_clock": 0, "tpot_eval_timeouts": 0}
    if evaluated is None or not len(evaluated):
        return out
    gens = evaluated.get("Generation")
    if gens is not None:
        g = gens.astype(float).to_numpy()
        if np.isfinite(g).any():
            out["tpot_generations_reached"] = int(np.nanmax(g)) + 1
    errors = evaluated.get("Eval Error")
    if errors is not None and objective in evaluated:
        err = errors.astype(object).to_numpy()
        score = evaluated[objective].astype(float).to_numpy()  # TPOT scores a failed pipeline NaN
        out["tpot_eval_timeouts"] = int(sum(e == "TIMEOUT" for e in err))
        no_error = np.array([e is None or (isinstance(e, float) and math.isnan(e)) for e in err])
        out["tpot_unevaluated_by_clock"] = int((no_error & ~np.isfinite(score)).sum())
    return out


def _family_table(evaluated: Any, objective: str, k: int) -> list[dict[str, Any]]:
    """The best unfitted pipeline of each of the ``k`` best final-regressor families TPOT evaluated.

    ``evaluated`` is ``TPOTRegressor.evaluated_individuals`` (one row per pipeline, the objective column
    holding the negated MAE, the unfitted pipeline in ``Instance``); best family first.
    """
    from sklearn.base import clone

    if evaluated is None or objective not in evaluated or "Instance" not in evaluated:
        return []
    scores = evaluated[objective].astype(float)
    table = evaluated[np.isfinite(scores)].sort_values(objective, ascending=False, kind="stable")
    out: list[dict[str, Any]] = []
    for _, row in table.iterrows():
        inst = row["Instance"]
        last = inst.steps[-1][1] if hasattr(inst, "steps") else inst
        family = type(last).__name__
        if family not in {m["family"] for m in out}:
            out.append({"family": family, "inner_mae": -float(row[objective]), "pipeline": clone(inst)})
        if len(out) >= k:
            break
    return out


def choose_candidate(
    cands: Sequence[dict[str, Any]], mae_tol: float, rule: str = "inner-cv"
) -> dict[str, Any]:
    """The rule of :func:`select_model` (:data:`SELECTION_RULES`). ``inner-cv``: among candidates
    (``mae``, ``auc`` or None, ``members``) with MAE within ``mae_tol`` (relative) of the lowest, the
    highest AUC, then fewer members, then lower MAE; when no candidate has an AUC, the lowest MAE, then
    fewer members. ``average``: the candidate with the most members (the mean of all families)."""
    if not cands:
        raise TrainError("no candidate pipelines to choose from")
    if rule not in SELECTION_RULES:
        raise TrainError(f"selection rule must be one of {', '.join(SELECTION_RULES)}, got {rule!r}")
    if rule == "average":
        return max(cands, key=lambda c: len(c["members"]))
    best_mae = min(c["mae"] for c in cands)
    ok = [c for c in cands if c["mae"] <= best_mae * (1.0 + mae_tol)]
    if all(c.get("auc") is not None for c in ok):
        return max(ok, key=lambda c: (c["auc"], -len(c["members"]), -c["mae"]))
    return min(ok, key=lambda c: (c["mae"], len(c["members"])))


def select_model(
    table: Sequence[dict[str, Any]],
    X: np.ndarray,
    y: np.ndarray,
    fold_ids: np.ndarray,
    good: Sequence[bool | None] | None,
    mae_tol: float = 0.05,
    rule: str = "inner-cv",
) -> tuple[Any, dict[str, Any]]:
    """Choose among TPOT's best family pipelines and their averages, on the training patients only.

    Candidates: each family's best pipeline, and the unweighted mean of the best 2, 3, ... families
    (a ``VotingRegressor``). Each is scored by the inner patient-grouped CV (``fold_ids``, TPOT's own
    folds; an average's out-of-fold prediction is the mean of its members', since each member is fitted
    alone): MAE over all rows, and the AUC of the score against the real good/poor labels (``good``).
    Rule: among the candidates whose MAE is within ``mae_tol`` (relative) of the lowest, the highest AUC
    (fewer members on a tie); without real labels, the lowest MAE. TPOT ranks by MAE alone, and on the
    heart corpus pipelines within 0.002 MAE of each other ranged 0.87-0.90 in pooled AUC over 5 CV
    assignments (``models/STUDIES_heart.md``): the MAE cannot tell them apart, the real labels can.

    ``rule="average"`` takes the mean of all the families whatever the inner figures say (they are still
    computed and recorded). In the nested CV of the whole procedure (``models/STUDIES_heart.md``), the inner-CV
    choice, made on about 100 real recordings, lost pooled AUC against this fixed average on each of 3
    fold assignments (0.896 / 0.895 / 0.879 against 0.901 / 0.903 / 0.894): the heart default.
    """
    from sklearn.base import clone
    from sklearn.ensemble import VotingRegressor
    from sklearn.metrics import roc_auc_score

    lab = np.array([np.nan if g is None else float(bool(g)) for g in (good or [None] * len(y))])
    has_lab = np.isfinite(lab)
    use_auc = bool(has_lab.any()) and len(set(lab[has_lab].tolist())) == 2
    oofs = []
    for m in table:
        oof = np.zeros(len(y))
        for f in np.unique(fold_ids):
            te = fold_ids == f
            oof[te] = np.clip(clone(m["pipeline"]).fit(X[~te], y[~te]).predict(X[te]), 0.0, 1.0)
        oofs.append(oof)
    subsets = [[i] for i in range(len(table))] + [list(range(n)) for n in range(2, len(table) + 1)]
    cands: list[dict[str, Any]] = []
    for idx in subsets:
        oof = np.mean([oofs[i] for i in idx], axis=0)
        auc = float(roc_auc_score(lab[has_lab], oof[has_lab])) if use_auc else None
        names = [table[i]["family"] for i in idx]
        cands.append({"members": idx, "families": names, "mae": float(np.mean(np.abs(oof - y))), "auc": auc})
    chosen = choose_candidate(cands, mae_tol, rule)
    idx = chosen["members"]
    if len(idx) == 1:
        model = clone(table[idx[0]]["pipeline"]).fit(X, y)
    else:
        model = VotingRegressor(
            [(f"m{j}_{table[i]['family']}", clone(table[i]["pipeline"])) for j, i in enumerate(idx)]
        ).fit(X, y)
    if rule == "average":
        text = f"the unweighted average of the best {len(table)} families (fixed in advance)"
    elif use_auc:
        text = f"highest real-label AUC within {mae_tol:.0%} of the lowest inner-CV MAE"
    else:
        text = "lowest inner-CV MAE (no real labels)"
    record = {
        "rule": text,
        "selection": rule,
        "chosen": chosen["families"],
        "candidates": cands,
        "families": [{k: v if k != "pipeline" else repr(v) for k, v in m.items()} for m in table],
    }
    return model, record


def train(spec: TrainSpec, *, command: str = "", progress: bool = True) -> dict[str, Any]:
    """Build, fit, evaluate, save ``<spec.out>/<structure>.joblib`` and ``report_<structure>.json``;
    return the report (the model card is rendered from it: :func:`run_train`).

    ``command`` is recorded in the report (the command line that makes it). Options (``spec``):
    ``features``: ``"all"`` (every feature of :data:`FEATURE_NAMES`) or ``"detectors"`` (only
    :data:`auscultate.estimators.features.LUNG_DETECTORS`; the saved pipeline then starts with a column-selecting
    ``FunctionTransformer`` so that it still takes the full feature vector). ``families``: how many of
    TPOT's best regressor families :func:`select_model` chooses among (1 = TPOT's own pick), by the rule
    ``selection_rule`` (:data:`SELECTION_RULES`).
    ``n_augment``: training-only recoloured degraded copies per source crop (see
    :func:`auscultate.estimators.corpus.build_corpus`). TPOT searches on the other rows (its search is then the same
    with or without them); the chosen pipeline is refitted on the training patients' rows including
    their augmented copies, and so is every CV fold's model. No augmented copy is ever scored.
    ``windows``: score each evaluated recording by its windows (:class:`auscultate.estimators.core.WindowRule`, saved
    in the model so that run-time scoring does the same); the model is fitted on whole-recording rows.
    """
    structure, seed, data_root = spec.structure, spec.seed, spec.data_root
    windows = spec.window_rule()
    check_arguments(structure, data_root, spec.feature_set, spec.selection_rule)
    test_fraction = spec.test_fraction
    if not 0.0 < test_fraction < 0.9:
        raise TrainError(f"test_fraction must be in (0, 0.9), got {test_fraction}")
    sim_mod = importlib.import_module(spec.sim) if spec.sim else None
    log = (lambda m: print(m, file=sys.stderr)) if progress else None
    samples, X, flagged, win = prepare_corpus(spec, sim_mod, windows, progress)
    groups = [s.group for s in samples]
    test_groups = split_groups(groups, test_fraction, seed)
    is_test = np.array([g in test_groups for g in groups])
    y = np.array([s.quality for s in samples])
    augmented = np.array([s.kind == "augmented" for s in samples])
    fit_rows = ~is_test & ~flagged & np.isfinite(y)
    from sklearn.inspection import permutation_importance
    from sklearn.linear_model import RidgeCV
    from sklearn.pipeline import Pipeline, make_pipeline
    from sklearn.preprocessing import FunctionTransformer, StandardScaler

    pipe, selection, used = fit_procedure(samples, X, flagged, ~is_test, spec=spec, log=log)
    cols = [FEATURE_NAMES.index(n) for n in used]
    linear = make_pipeline(StandardScaler(), RidgeCV(alphas=np.logspace(-3, 3, 13)))
    if spec.feature_set != "all":
        select = FunctionTransformer(np.take, kw_args={"indices": cols, "axis": 1})
        linear = Pipeline([("select_features", select), *linear.steps])
    linear.fit(X[fit_rows], y[fit_rows])
    const = float(np.mean(y[fit_rows]))
    test_idx = np.nonzero(is_test & ~augmented)[0]
    test_samples = [samples[i] for i in test_idx]
    tflag = flagged[test_idx]
    twin = [win[i] for i in test_idx] if win is not None else None
    test_pred = predict_scores(pipe, X[test_idx], tflag, twin, windows)
    res_model = evaluate_predictions(test_samples, test_pred, tflag)
    res_linear = evaluate_predictions(
        test_samples, predict_scores(linear, X[test_idx], tflag, twin, windows), tflag
    )
    cpred = np.full(test_idx.size, const)
    cpred[tflag] = 0.0
    res_const = evaluate_predictions(test_samples, cpred, tflag)
    wmeta = {"windows": windows.as_dict()} if windows is not None else {}
    est = QualityEstimator(structure, pipe, wmeta)
    if sim_mod is not None:
        res_model.update(sim_sweep_spearman(lambda a, r: est.score(a, r).quality, structure, sim_mod))
        res_linear.update(
            sim_sweep_spearman(
                lambda a, r: QualityEstimator(structure, linear, wmeta).score(a, r).quality,
                structure,
                sim_mod,
            )
        )
    imp_rows = is_test & ~augmented & ~flagged & np.isfinite(y)
    imp = permutation_importance(
        pipe, X[imp_rows], y[imp_rows], scoring="neg_mean_absolute_error", n_repeats=5, random_state=seed
    )
    importance = sorted(
        (
            (FEATURE_NAMES[i], float(imp.importances_mean[i]), float(imp.importances_std[i]))
            for i in range(len(FEATURE_NAMES))
        ),
        key=lambda t: -t[1],
    )
    cv_rep = group_cv(pipe, X, y, flagged, samples, spec.cv_folds, seed, windows=win, rule=windows)
    report: dict[str, Any] = {
        "structure": structure,
        "pipeline": repr(pipe),
        "selection": selection,
        "features_used": used,
        "n_samples": len(samples),
        "n_train_rows": int(fit_rows.sum()),
        "n_test_rows": int(test_idx.size),
        "n_augment": spec.augment_copies,
        "windows": windows.as_dict() if windows is not None else None,
        "train_counts": _counts([samples[i] for i in np.nonzero(fit_rows)[0]]),
        "test_counts": _counts(test_samples),
        "test_groups": sorted(test_groups),
        "model": res_model,
        "model_intervals": bootstrap_intervals(test_samples, test_pred, seed=seed),
        "baseline_linear": res_linear,
        "baseline_constant": res_const | {"value": const},
        "importance": importance,
        "group_cv": cv_rep,
        "budget": spec.budget(),
        "seed": seed,
        "versions": package_versions(),
        "data_hashes": data_hashes(data_root) if data_root is not None else {},
        "command": command,
    }
    est.meta = {k: report[k] for k in ("structure", "pipeline", "seed", "versions", "command", "budget")}
    est.meta.update(wmeta)
    est.meta["metrics"] = {k: v for k, v in res_model.items() if not isinstance(v, list | dict)}
    out_dir = Path(spec.out)
    save_model(out_dir / f"{structure}.joblib", est)
    (out_dir / f"report_{structure}.json").write_text(json.dumps(report, indent=1, default=str))
    return report


def check_arguments(
    structure: str, data_root: Path | None, features: str, selection: str = "inner-cv"
) -> None:
    """Raise :class:`TrainError` naming what is wrong with a structure, data folder, feature set or
    selection rule."""
    if structure not in ("heart", "lung"):
        raise TrainError(f"structure must be 'heart' or 'lung', got {structure!r}")
    if data_root is not None and not Path(data_root).is_dir():
        raise TrainError(f"data folder {data_root} does not exist; pass --data <shared/data>")
    if features not in ("all", "detectors"):
        raise TrainError(f"features must be 'all' or 'detectors', got {features!r}")
    if selection not in SELECTION_RULES:
        raise TrainError(f"selection must be one of {', '.join(SELECTION_RULES)}, got {selection!r}")


def prepare_corpus(
    spec: TrainSpec, sim_module: Any, windows: WindowRule | None, progress: bool
) -> tuple[list[Sample], np.ndarray, np.ndarray, list[np.ndarray | None] | None]:
    """``(samples, X, flagged, window_rows)``: the corpus (:func:`auscultate.estimators.corpus.build_corpus`) and
    its features as the run time computes them (window rows only with a window rule)."""
    structure = spec.structure
    samples = build_corpus(
        structure,
        spec.data_root,
        seed=spec.seed,
        n_degrade=spec.degrade_copies,
        n_sim=spec.n_sim,
        labeled=spec.labeled,
        max_sources=spec.max_sources,
        sim_module=sim_module,
        progress=None,
        max_real=spec.max_real,
        n_augment=spec.augment_copies,
    )
    if progress:
        print(f"{structure}: {len(samples)} samples; featurising", file=sys.stderr)
    X, flagged = featurize_samples(samples, structure, progress)
    win = featurize_sample_windows(samples, structure, windows, progress) if windows is not None else None
    return samples, X, flagged, win


def fit_procedure(
    samples: Sequence[Sample],
    X: np.ndarray,
    flagged: np.ndarray,
    train_patients: np.ndarray,
    *,
    spec: TrainSpec,
    log: Any = None,
    keep_table: bool = False,
) -> tuple[Any, dict[str, Any], list[str]]:
    """The whole training procedure on the rows of ``train_patients`` (a row mask): TPOT's search and
    :func:`select_model` on the usable non-augmented rows, the chosen model refitted with the augmented
    copies when there are any, and with ``features="detectors"`` a column-selecting first step so that
    the model takes the full feature vector. The search budget, seed, features, families and selection
    rule are ``spec``'s. Returns ``(model, selection record, features used)``.

    :func:`train` runs it once on the split's training patients; :mod:`auscultate.estimators.nested` once per outer
    fold, so that no choice of the procedure sees the patients a fold scores."""
    from sklearn.base import clone
    from sklearn.pipeline import Pipeline
    from sklearn.preprocessing import FunctionTransformer

    y = np.array([s.quality for s in samples])
    augmented = np.array([s.kind == "augmented" for s in samples])
    fit_rows = train_patients & ~flagged & np.isfinite(y)
    trainable = fit_rows & ~augmented
    if trainable.sum() < 10:
        raise TrainError(f"only {int(trainable.sum())} usable training samples; add data")
    features, generations = spec.feature_set, spec.generations
    used = list(FEATURE_NAMES) if features == "all" else list(LUNG_DETECTORS)
    cols = [FEATURE_NAMES.index(n) for n in used]
    rows = [int(i) for i in np.nonzero(trainable)[0]]
    gtr = [samples[i].group for i in rows]
    good_tr = [samples[i].good if samples[i].kind == "real" else None for i in rows]
    if log:
        log(f"TPOT: {len(rows)} rows, {generations} generations x {spec.population}, cv {spec.cv}")
    pipe, selection = fit_tpot(
        X[rows][:, cols],
        y[rows],
        gtr,
        generations,
        spec.population,
        spec.cv,
        spec.max_time_mins,
        spec.n_jobs,
        spec.seed,
        good_tr,
        spec.families,
        keep_table=keep_table,
        selection_rule=spec.selection_rule,
    )
    if log and selection.get("tpot_clock_bound"):
        log(
            f"warning: the clock shaped TPOT's search ({selection['tpot_generations_reached']} of"
            f" {generations} generations, {selection['tpot_unevaluated_by_clock']} pipelines left"
            f" unevaluated, {selection['tpot_eval_timeouts']} timed out): another machine can pick other"
            " pipelines; raise --max-time-mins for a reproducible model"
        )
    if augmented[fit_rows].any():
        pipe = clone(pipe).fit(X[fit_rows][:, cols], y[fit_rows])
    if features != "all":
        select = FunctionTransformer(np.take, kw_args={"indices": cols, "axis": 1})
        steps = pipe.steps if isinstance(pipe, Pipeline) else [("model", pipe)]
        pipe = Pipeline([("select_features", select), *steps])
    return pipe, selection, used


def group_cv(
    pipe: Any,
    X: np.ndarray,
    y: np.ndarray,
    flagged: np.ndarray,
    samples: Sequence[Sample],
    k: int,
    seed: int,
    repeats: int = 5,
    windows: Sequence[np.ndarray | None] | None = None,
    rule: WindowRule | None = None,
) -> dict[str, Any]:
    """Patient-grouped k-fold CV of the found pipeline (refit per fold with ``sklearn.clone``).

    Besides the per-fold metrics, ``pooled`` holds the metrics of all out-of-fold predictions together
    (every real recording scored by a model that did not train on its patient; one AUC over all of
    them rather than the mean of 5 small-fold AUCs) and ``pooled_reliability`` its calibration table.
    ``repeated`` holds the pooled metrics of :data:`REPEATED_KEYS` for ``repeats`` fold assignments
    (seeds ``seed + 1 ... seed + repeats``, the first being the one above): with ~40 real recordings per
    fold, which patients share a fold moves the pooled AUC by about +-0.01-0.02, so one assignment is
    not enough to compare a figure with a target.

    Each fold's model also trains on the ``augmented`` copies of its training patients; augmented copies
    are never scored. Per dataset, patients are dealt round-robin into ``k`` folds (so with 5 ICBHI patients and k=5 this is
    leave-one-patient-out). Returns the per-fold metrics and their mean and std.
    """
    from sklearn.base import clone

    groups = [s.group for s in samples]
    augmented = np.array([s.kind == "augmented" for s in samples])
    per_fold: list[dict[str, Any]] = []
    summary: dict[str, Any] = {"k": k, "folds": per_fold}
    repeated: dict[str, list[float]] = {key: [] for key in REPEATED_KEYS}
    for r in range(max(1, repeats)):
        folds = dataset_folds(groups, k, seed + 1 + r)
        oof = np.full(len(samples), np.nan)
        for f in range(k):
            te = (folds == f) & ~augmented  # augmented copies train, never score
            tr = (folds != f) & ~flagged & np.isfinite(y)
            if tr.sum() < 10 or te.sum() == 0:
                continue
            m = clone(pipe).fit(X[tr], y[tr])
            idx = np.nonzero(te)[0]
            widx = [windows[int(i)] for i in idx] if windows is not None else None
            oof[idx] = predict_scores(m, X[idx], flagged[idx], widx, rule)
            if r == 0:
                res = evaluate_predictions([samples[int(i)] for i in idx], oof[idx], flagged[idx])
                per_fold.append({key: res.get(key) for key in CV_KEYS})
        done = np.nonzero(np.isfinite(oof))[0]
        if not done.size:
            continue
        pooled = evaluate_predictions([samples[int(i)] for i in done], oof[done], flagged[done])
        if r == 0:
            summary["pooled"] = {key: v for key, v in pooled.items() if not isinstance(v, list)}
            summary["pooled_reliability"] = pooled.get("reliability", [])
            summary["pooled_intervals"] = bootstrap_intervals(
                [samples[int(i)] for i in done], oof[done], seed=seed
            )
        for key in REPEATED_KEYS:
            if pooled.get(key) is not None:
                repeated[key].append(float(pooled[key]))
    summary["repeated"] = {
        "n": max(1, repeats),
        **{
            key: {"mean": float(np.mean(v)), "std": float(np.std(v)), "values": v}
            for key, v in repeated.items()
            if v
        },
    }
    for key in CV_KEYS:
        vals = [r[key] for r in per_fold if r.get(key) is not None]
        summary[f"{key}_mean"] = float(np.mean(vals)) if vals else None
        summary[f"{key}_std"] = float(np.std(vals)) if vals else None
    return summary


def _counts(samples: Sequence[Sample]) -> dict[str, int]:
    out: dict[str, int] = {}
    for s in samples:
        key = f"{s.dataset}/{s.kind}"
        out[key] = out.get(key, 0) + 1
    return dict(sorted(out.items()))


def run_train(spec: TrainSpec, command: str, *, progress: bool = True) -> int:
    """Train (:func:`train`), then write the model card rendered from the report
    (:func:`auscultate.estimators.card.write_model_card`) and print the held-out figures; a bad option is
    one line ``error: ...`` on stderr and exit code 2. The command-line entry points call it."""
    try:
        rep = train(spec, command=command, progress=progress)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    write_model_card(Path(spec.out) / f"MODEL_CARD_{spec.structure}.md", rep)
    m = rep["model"]
    print(json.dumps({k: v for k, v in m.items() if not isinstance(v, list | dict)}, indent=1))
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    prog = "python -m auscultate.estimators.train"
    args = build_parser(TrainSpec, prog, (__doc__ or "").split("\n")[0]).parse_args(argv)
    return run_train(spec_from_args(TrainSpec, args), f"{prog} " + " ".join(argv))


if __name__ == "__main__":
    raise SystemExit(main())
