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

import argparse
import contextlib
import hashlib
import importlib
import importlib.metadata as md
import json
import math
import platform
import sys
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np

from .core import MODELS_DIR, QualityEstimator, WindowRule, featurize, featurize_windows, save_model
from .corpus import Sample, build_corpus, split_groups
from .evaluate import CV_KEYS, bootstrap_intervals, evaluate_predictions, sim_sweep_spearman
from .features import FEATURE_NAMES, LUNG_DETECTORS

__all__ = [
    "TrainError",
    "check_arguments",
    "featurize_samples",
    "fit_procedure",
    "fit_tpot",
    "tpot_notices_silenced",
    "prepare_corpus",
    "procedure_kwargs",
    "train",
    "main",
    "REGRESSORS",
    "SCALERS",
]

Structure = Literal["heart", "lung"]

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
    fold_ids = _dataset_folds(groups, cv, seed)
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


SELECTION_RULES = ("average", "inner-cv")
""":func:`select_model`'s rules. ``average``: the unweighted mean of all the best families' pipelines,
fixed in advance. ``inner-cv``: the candidate that the training patients' inner CV scores best (real-label
AUC within a tolerance of the lowest MAE; the lowest MAE without real labels)."""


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
    assignments (model card): the MAE cannot tell them apart, the real labels can.

    ``rule="average"`` takes the mean of all the families whatever the inner figures say (they are still
    computed and recorded). In the nested CV of the whole procedure (heart model card), the inner-CV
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


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _data_hashes(data_root: Path, structure: Structure) -> dict[str, str]:
    """sha256 of the bundle's SHA256SUMS (covers every file) and of each dataset's label tables."""
    root = Path(data_root)
    files = [root / "SHA256SUMS", root / "MANIFEST.md"]
    files += [
        root / "heart/pascal_chsc2011/INCLUDED_files_with_labels.csv",
        root / "heart/circor_2022/DERIVED_quality_proxy.csv",
        root / "heart/circor_2022/training_data.csv",
    ]
    out = {}
    for f in files:
        if f.is_file():
            out[str(f.relative_to(root))] = _sha256(f)
    return out


def _versions() -> dict[str, str]:
    pk = ["numpy", "scipy", "scikit-learn", "noisereduce", "soundfile", "joblib", "tpot", "dask"]
    out = {"python": platform.python_version()}
    for p in pk:
        try:
            out[p] = md.version(p)
        except md.PackageNotFoundError:
            out[p] = "absent"
    return out


def _predict(
    pipe: Any,
    X: np.ndarray,
    flagged: np.ndarray,
    windows: Sequence[np.ndarray | None] | None = None,
    rule: WindowRule | None = None,
) -> np.ndarray:
    """Scores of rows ``X`` (flagged ones 0); with a window ``rule``, each row's score is the rule's
    quantile of its ``windows`` rows' scores, as :meth:`QualityEstimator.score` computes it."""
    if rule is None or windows is None:
        p = np.clip(np.asarray(pipe.predict(X), dtype=float), 0.0, 1.0)
    else:
        rows = [np.asarray(w) for w in windows]
        allp = np.clip(np.asarray(pipe.predict(np.vstack(rows)), dtype=float), 0.0, 1.0)
        ends = np.cumsum([r.shape[0] for r in rows])
        p = np.array([rule.aggregate(part) for part in np.split(allp, ends[:-1])])
    p[flagged] = 0.0
    return p


def train(
    structure: Structure,
    data_root: Path | None,
    out_dir: Path = MODELS_DIR,
    generations: int = 5,
    population: int = 20,
    cv: int = 4,
    max_time_mins: float = 6.0,
    n_jobs: int = 1,
    seed: int = 0,
    n_degrade: int = 6,
    n_sim: int = 150,
    max_sources: int | None = None,
    max_real: int | None = None,
    labeled: Path | None = None,
    test_fraction: float = 0.25,
    sim_module: str | None = "auscultate.adapters.sim.sound",
    command: str = "",
    progress: bool = True,
    write_card: bool = True,
    cv_folds: int = 5,
    features: str = "all",
    families: int = 4,
    n_augment: int = 0,
    windows: WindowRule | None = None,
    selection_rule: str = "inner-cv",
) -> dict[str, Any]:
    """Build, fit, evaluate, save ``<out_dir>/<structure>.joblib`` (+ model card); return the report.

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
    check_arguments(structure, data_root, features, selection_rule)
    if not 0.0 < test_fraction < 0.9:
        raise TrainError(f"test_fraction must be in (0, 0.9), got {test_fraction}")
    sim_mod = importlib.import_module(sim_module) if sim_module else None
    log = (lambda m: print(m, file=sys.stderr)) if progress else None
    samples, X, flagged, win = prepare_corpus(
        structure,
        data_root,
        seed=seed,
        n_degrade=n_degrade,
        n_sim=n_sim,
        labeled=labeled,
        max_sources=max_sources,
        sim_module=sim_mod,
        max_real=max_real,
        n_augment=n_augment,
        windows=windows,
        progress=progress,
    )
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

    pipe, selection, used = fit_procedure(
        samples,
        X,
        flagged,
        ~is_test,
        generations=generations,
        population=population,
        cv=cv,
        max_time_mins=max_time_mins,
        n_jobs=n_jobs,
        seed=seed,
        features=features,
        families=families,
        log=log,
        selection_rule=selection_rule,
    )
    cols = [FEATURE_NAMES.index(n) for n in used]
    linear = make_pipeline(StandardScaler(), RidgeCV(alphas=np.logspace(-3, 3, 13)))
    if features != "all":
        select = FunctionTransformer(np.take, kw_args={"indices": cols, "axis": 1})
        linear = Pipeline([("select_features", select), *linear.steps])
    linear.fit(X[fit_rows], y[fit_rows])
    const = float(np.mean(y[fit_rows]))
    test_idx = np.nonzero(is_test & ~augmented)[0]
    test_samples = [samples[i] for i in test_idx]
    tflag = flagged[test_idx]
    twin = [win[i] for i in test_idx] if win is not None else None
    test_pred = _predict(pipe, X[test_idx], tflag, twin, windows)
    res_model = evaluate_predictions(test_samples, test_pred, tflag)
    res_linear = evaluate_predictions(
        test_samples, _predict(linear, X[test_idx], tflag, twin, windows), tflag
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
    cv_rep = _group_cv(pipe, X, y, flagged, samples, cv_folds, seed, windows=win, rule=windows)
    report: dict[str, Any] = {
        "structure": structure,
        "pipeline": repr(pipe),
        "selection": selection,
        "features_used": used,
        "n_samples": len(samples),
        "n_train_rows": int(fit_rows.sum()),
        "n_test_rows": int(test_idx.size),
        "n_augment": n_augment,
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
        "budget": {
            "generations": generations,
            "population": population,
            "cv": cv,
            "max_time_mins": max_time_mins,
            "families": families,
            "selection": selection_rule,
        },
        "seed": seed,
        "versions": _versions(),
        "data_hashes": _data_hashes(Path(data_root), structure) if data_root is not None else {},
        "command": command,
    }
    est.meta = {k: report[k] for k in ("structure", "pipeline", "seed", "versions", "command", "budget")}
    est.meta.update(wmeta)
    est.meta["metrics"] = {k: v for k, v in res_model.items() if not isinstance(v, list | dict)}
    out_dir = Path(out_dir)
    save_model(out_dir / f"{structure}.joblib", est)
    (out_dir / f"report_{structure}.json").write_text(json.dumps(report, indent=1, default=str))
    if write_card:
        from .card import write_model_card

        write_model_card(out_dir / f"MODEL_CARD_{structure}.md", report)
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
    structure: Structure,
    data_root: Path | None,
    *,
    seed: int,
    n_degrade: int,
    n_sim: int,
    labeled: Path | None,
    max_sources: int | None,
    sim_module: Any,
    max_real: int | None,
    n_augment: int,
    windows: WindowRule | None,
    progress: bool,
) -> tuple[list[Sample], np.ndarray, np.ndarray, list[np.ndarray | None] | None]:
    """``(samples, X, flagged, window_rows)``: the corpus (:func:`auscultate.estimators.corpus.build_corpus`) and
    its features as the run time computes them (window rows only with a window rule)."""
    samples = build_corpus(
        structure,
        data_root,
        seed=seed,
        n_degrade=n_degrade,
        n_sim=n_sim,
        labeled=labeled,
        max_sources=max_sources,
        sim_module=sim_module,
        progress=None,
        max_real=max_real,
        n_augment=n_augment,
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
    generations: int,
    population: int,
    cv: int,
    max_time_mins: float,
    n_jobs: int,
    seed: int,
    features: str,
    families: int,
    log: Any = None,
    keep_table: bool = False,
    selection_rule: str = "inner-cv",
) -> tuple[Any, dict[str, Any], list[str]]:
    """The whole training procedure on the rows of ``train_patients`` (a row mask): TPOT's search and
    :func:`select_model` on the usable non-augmented rows, the chosen model refitted with the augmented
    copies when there are any, and with ``features="detectors"`` a column-selecting first step so that
    the model takes the full feature vector. Returns ``(model, selection record, features used)``.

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
    used = list(FEATURE_NAMES) if features == "all" else list(LUNG_DETECTORS)
    cols = [FEATURE_NAMES.index(n) for n in used]
    rows = [int(i) for i in np.nonzero(trainable)[0]]
    gtr = [samples[i].group for i in rows]
    good_tr = [samples[i].good if samples[i].kind == "real" else None for i in rows]
    if log:
        log(f"TPOT: {len(rows)} rows, {generations} generations x {population}, cv {cv}")
    pipe, selection = fit_tpot(
        X[rows][:, cols],
        y[rows],
        gtr,
        generations,
        population,
        cv,
        max_time_mins,
        n_jobs,
        seed,
        good_tr,
        families,
        keep_table=keep_table,
        selection_rule=selection_rule,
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


def _dataset_folds(groups: Sequence[str], k: int, seed: int) -> np.ndarray:
    """Fold per row: per dataset (group prefix), patients dealt round-robin into ``k`` folds (seeded)."""
    rng = np.random.default_rng(seed)
    fold_of: dict[str, int] = {}
    by_prefix: dict[str, list[str]] = {}
    for g in sorted(set(groups)):
        by_prefix.setdefault(g.split("_", 1)[0], []).append(g)
    for _, gs in sorted(by_prefix.items()):
        for i, g in enumerate(rng.permutation(gs)):
            fold_of[str(g)] = i % k
    return np.array([fold_of[g] for g in groups])


REPEATED_KEYS = CV_KEYS[: CV_KEYS.index("mae_degraded") + 1]
"""Pooled out-of-fold metrics reported over several fold assignments (``group_cv["repeated"]``): the
real-label AUCs and the degradation MAE, the leading part of :data:`CV_KEYS`."""


def _group_cv(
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
        folds = _dataset_folds(groups, k, seed + 1 + r)
        oof = np.full(len(samples), np.nan)
        for f in range(k):
            te = (folds == f) & ~augmented  # augmented copies train, never score
            tr = (folds != f) & ~flagged & np.isfinite(y)
            if tr.sum() < 10 or te.sum() == 0:
                continue
            m = clone(pipe).fit(X[tr], y[tr])
            idx = np.nonzero(te)[0]
            widx = [windows[int(i)] for i in idx] if windows is not None else None
            oof[idx] = _predict(m, X[idx], flagged[idx], widx, rule)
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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m auscultate.estimators.train", description=__doc__.split("\n")[0])
    p.add_argument("--structure", choices=["heart", "lung"], required=True)
    p.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    p.add_argument("--out", type=Path, default=MODELS_DIR)
    p.add_argument("--generations", type=int, default=5)
    p.add_argument("--population", type=int, default=20)
    p.add_argument("--cv", type=int, default=4)
    p.add_argument("--max-time-mins", type=float, default=6.0)
    p.add_argument("--n-jobs", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--n-degrade", type=int, default=None, help="degraded copies per source crop (6 heart, 48 lung)"
    )
    p.add_argument(
        "--n-augment",
        type=int,
        default=None,
        help="training-only recoloured degraded copies per source crop (0 heart, 96 lung)",
    )
    p.add_argument("--cv-folds", type=int, default=5, help="patient-grouped CV folds for the report")
    p.add_argument(
        "--window-seconds",
        type=float,
        default=None,
        help="score a recording by windows this long (3 heart; 0 = whole recordings, lung's default)",
    )
    p.add_argument("--window-hop", type=float, default=None, help="seconds between window starts (= window)")
    p.add_argument("--window-quantile", type=float, default=0.25, help="quantile of the window scores (0.25)")
    p.add_argument(
        "--features",
        choices=["all", "detectors"],
        default=None,
        help="model inputs: all features, or the level detectors only (default: all heart, detectors lung)",
    )
    p.add_argument(
        "--families",
        type=int,
        default=4,
        help="choose among the best pipelines of this many regressor families TPOT found, and their"
        " averages, by inner CV (1: TPOT's own pick)",
    )
    p.add_argument(
        "--selection",
        choices=list(SELECTION_RULES),
        default=None,
        help="how to choose among them: 'average' (the mean of all, heart default) or 'inner-cv' (the"
        " best by the training patients' inner CV, lung default)",
    )
    p.add_argument("--n-sim", type=int, default=150)
    p.add_argument("--max-sources", type=int, default=None)
    p.add_argument("--max-real", type=int, default=None, help="cap recordings per real dataset (quick runs)")
    p.add_argument("--no-data", action="store_true", help="use only --labeled and the simulator")
    p.add_argument("--labeled", type=Path, default=None, help="folder with WAVs + labels.csv (file,quality)")
    p.add_argument(
        "--sim-module", default="auscultate.adapters.sim.sound", help="module with synthesize/force_factor; '' for none"
    )
    p.add_argument(
        "--paper-budget", action="store_true", help="generations 100, population 100 (the paper's)"
    )
    return p


def window_rule_from_args(args: argparse.Namespace) -> WindowRule | None:
    """The window rule the parsed ``--window-*`` options ask for (heart default 3 s, lung none); a bad
    rule raises ``ValueError`` with what was wrong."""
    wsec = (
        args.window_seconds
        if args.window_seconds is not None
        else (3.0 if args.structure == "heart" else 0.0)
    )
    if wsec <= 0:
        return None
    return WindowRule(wsec, args.window_hop if args.window_hop is not None else wsec, args.window_quantile)


def procedure_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """The keyword arguments of :func:`train` (and :func:`auscultate.estimators.nested.nested_cv`) that the parsed
    options give, with the per-structure defaults filled in; a bad window rule raises ``ValueError``."""
    heart = args.structure == "heart"
    if args.paper_budget:
        args.generations, args.population, args.max_time_mins = 100, 100, 24 * 60.0
    return {
        "generations": args.generations,
        "population": args.population,
        "cv": args.cv,
        "max_time_mins": args.max_time_mins,
        "n_jobs": args.n_jobs,
        "seed": args.seed,
        "n_degrade": args.n_degrade if args.n_degrade is not None else (6 if heart else 48),
        "n_augment": args.n_augment if args.n_augment is not None else (0 if heart else 96),
        "families": args.families,
        "selection_rule": args.selection or ("average" if heart else "inner-cv"),
        "features": args.features or ("all" if heart else "detectors"),
        "windows": window_rule_from_args(args),
        "n_sim": args.n_sim,
        "max_sources": args.max_sources,
        "max_real": args.max_real,
        "labeled": args.labeled,
        "sim_module": args.sim_module or None,
    }


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cmd = "python -m auscultate.estimators.train " + " ".join(argv if argv is not None else sys.argv[1:])
    try:
        kw = procedure_kwargs(args)
        rep = train(
            args.structure,
            None if args.no_data else args.data,
            args.out,
            cv_folds=args.cv_folds,
            command=cmd,
            **kw,
        )
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    m = rep["model"]
    print(json.dumps({k: v for k, v in m.items() if not isinstance(v, list | dict)}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
