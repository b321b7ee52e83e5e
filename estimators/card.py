"""Model card writer: features, versions, data and hashes, metrics with baselines, command, licenses."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from .corpus import AUGMENT_TILT, DEVICE_TILT
from .evaluate import CV_KEYS
from .features import FEATURE_NAMES

__all__ = ["write_model_card", "main"]

LICENSES = """\
* **PASCAL CHSC 2011** (heart, real good/poor labels): license **UNCLEAR** - no data license was found
  (the mirror's GPL-3.0 covers its code, not the data). Cite: Bentley P, Nordehn G, Coimbra M, Mannor S.
  *The PASCAL Classifying Heart Sounds Challenge 2011 (CHSC2011) Results.* Check the terms before
  shipping a model trained on it publicly.
* **CirCor DigiScope 2022** (heart, weak labels and clean degradation sources): ODC-By 1.0. Cite Oliveira J
  et al., *The CirCor DigiScope Dataset: From Murmur Detection to Murmur Classification*, IEEE JBHI
  26(6):2524-2535, 2022; the PhysioNet record; Goldberger AL et al., Circulation 101(23):e215-e220, 2000.
* **ICBHI 2017** (lung sources; heart model: breath-over-heart noise): stated "freely available for
  research"; CC BY 4.0 could not be verified. Cite Rocha BM et al., *An open access database for the
  evaluation of respiratory sound classification algorithms*, Physiol Meas 40(3):035001, 2019.
* PhysioNet/CinC 2016 is not used for training (its REFERENCE-SQI.csv quality labels are absent).
"""


def _means(cv_: dict[str, Any]) -> dict[str, Any]:
    """``{metric: mean over folds}`` from a grouped-CV summary (keys ``<metric>_mean``)."""
    return {k[: -len("_mean")]: v for k, v in cv_.items() if k.endswith("_mean")}


def _limits(s: str, rep: dict[str, Any], nested: dict[str, Any] | None = None) -> str:
    """The limitations paragraph, with this report's numbers (and the nested CV report's, if any)."""
    m = rep["model"]
    nest_view: tuple[tuple[str, dict[str, Any]], ...] = ()
    if nested:
        nrep = nested.get("repeated") or {}
        if int(nrep.get("n") or 1) > 1:  # pooled per fold assignment: the first, and the mean of all
            nest_view = (
                ("the nested CV's first fold assignment", nested.get("pooled") or {}),
                (
                    f"the nested CV averaged over its {nrep['n']} fold assignments",
                    {k: v["mean"] for k, v in nrep.items() if isinstance(v, dict)},
                ),
            )
        else:
            nest_view = (("the nested CV, pooled", nested.get("pooled") or {}),)
    cv_ = rep.get("group_cv") or {}
    pool = cv_.get("pooled") or {}
    f = _fmt
    if s == "heart":
        rpt = {k: v["mean"] for k, v in (cv_.get("repeated") or {}).items() if isinstance(v, dict)}
        views = (
            ("the split", m),
            ("the CV mean of folds", _means(cv_)),
            ("the pooled CV", pool),
            ("the pooled CV averaged over fold assignments", rpt),
            *nest_view,
        )

        def where(key: str, req: float) -> str:
            return _where(views, key, req, higher_is_better=True)

        return (
            "**Limitations.** The real good/poor labels are binary (PASCAL), so their mapping to 0.8/0.25 is"
            f" a convention. The held-out split has only {m.get('n_real')} real recordings (AUC"
            f" {f(m.get('auc_real'))}); the patient-grouped CV gives {f(cv_.get('auc_real_mean'))} as the"
            f" mean of folds and {f(pool.get('auc_real'))} pooled out-of-fold over all {pool.get('n_real')}"
            " recordings (every recording scored by a model that never saw its patient), and"
            f" {_fmt(rpt.get('auc_real'))} pooled, averaged over"
            f" {(cv_.get('repeated') or {}).get('n', 'n/a')} fold assignments (the most stable figure: which"
            " patients share a fold moves the pooled AUC by about +-0.01-0.02)."
            + _interval_sentence(
                (("the split", rep.get("model_intervals")), ("the pooled CV", cv_.get("pooled_intervals"))),
                "auc_real",
                0.90,
            )
            + f" The 0.90 AUC target is **{where('auc_real', 0.90)}**; the 4 s crop target (0.82) is"
            f" **{where('auc_crop4', 0.82)}**. The weak spot is murmurs: among PASCAL *murmur* recordings"
            f" clean vs noisy has AUC {f(pool.get('auc_real_murmur'))} pooled, against"
            f" {f(pool.get('auc_real_normal'))} among *normal* ones. Short recordings are the other: in the"
            " model-selection study below, AUC was 0.75 under 3 s and 0.81 for 3-6 s, against 0.95-0.97 for"
            " longer ones (an exam records 10 s). The estimator flags"
            f" {pool.get('n_real_flagged', 'n/a')} of the {pool.get('n_real')} recordings (`too_short`"
            " under 1 s, less than one heart cycle; `silent`; `clipped`) and scores them 0 by rule;"
            " over the recordings it does score, the pooled AUC is"
            f" {f(pool.get('auc_real_scorable'))} ({_fmt(rpt.get('auc_real_scorable'))} averaged over fold"
            " assignments; target 0.90 **"
            + where("auc_real_scorable", 0.90)
            + "**). PhysioNet 2016 is not used (no quality labels in the bundle)."
        )
    nmean = (nested or {}).get("mae_degraded_mean")
    return (
        "**Limitations.** No real lung quality labels exist here: the score is learnt from degradations of"
        " 10 ICBHI recordings of 5 patients (4 devices) and from the simulator, and is checked only on"
        f" them. With 5 patients the held-out split is a single patient (MAE {f(m.get('mae_degraded'))});"
        " the grouped CV is leave-one-patient-out (per-fold MAE "
        + ", ".join(f(x.get("mae_degraded")) for x in cv_.get("folds", []))
        + f"; mean {f(cv_.get('mae_degraded_mean'))}, pooled out-of-fold {f(pool.get('mae_degraded'))},"
        " pooled weighs patient 104's 6 recordings most). **The 0.0733 target is "
        + _where(
            (
                ("the split", m),
                ("the CV mean of folds", _means(cv_)),
                ("the pooled CV", pool),
                *nest_view,
                *(
                    (("the nested CV, mean of patients", {"mae_degraded": nmean}),)
                    if nmean is not None
                    else ()
                ),
            ),
            "mae_degraded",
            0.0733,
            higher_is_better=False,
        )
        + "**. What makes it hard: the sources differ (patient 105's Meditron recording is mostly hiss above 1 kHz, 102's has 95 % of"
        " its power below 50 Hz), and a model trained on four patients misjudges the fifth's clean sound."
        " Crackles and wheezes are treated as part of the lung sound, not as noise."
    )


INTERVALS_NOTE = (
    "Figures in brackets: 95 % patient-clustered bootstrap intervals (`auscultate.estimators.evaluate."
    "bootstrap_intervals`: the patients are drawn with replacement, each with all its recordings, 2000"
    " draws). They show how far a figure could move with other patients of the same kind; a target"
    " inside an interval is neither shown met nor shown missed by that view alone."
)


def _with_interval(value: Any, intervals: dict[str, Any] | None, key: str) -> Any:
    """``value`` as a table cell with its bootstrap interval ``[lo, hi]`` when ``intervals`` has ``key``."""
    ci = (intervals or {}).get(key)
    if not isinstance(ci, dict) or value is None:
        return value
    d = 4 if key.startswith("mae") else 3  # an MAE target is given to 4 decimals, an AUC to 2
    return f"{value if isinstance(value, str) else _fmt(value)} [{ci['lo']:.{d}f}, {ci['hi']:.{d}f}]"


def _interval_sentence(views: Any, key: str, req: float) -> str:
    """`` The 95 % patient-bootstrap interval of <key> is [..] on <view> (n patients) ...`` and whether
    ``req`` lies inside each; empty without intervals."""
    have = [(n, ci[key]) for n, ci in views if isinstance((ci or {}).get(key), dict)]
    if not have:
        return ""
    parts = [f"[{c['lo']:.3f}, {c['hi']:.3f}] on {n} ({c['n_groups']} patients)" for n, c in have]
    inside = [n for n, c in have if c["lo"] <= req <= c["hi"]]
    tail = (
        f"; {req:.2f} lies inside {'both' if len(inside) == 2 == len(have) else ' and '.join(inside)}, so"
        " these recordings can neither confirm nor rule out the target"
        if len(inside) == len(have)
        else (f"; {req:.2f} lies inside the interval of {' and '.join(inside)}" if inside else "")
    )
    return f" The 95 % patient-bootstrap interval of `{key}` is {' and '.join(parts)}{tail}."


def _where(views: Any, key: str, req: float, higher_is_better: bool) -> str:
    """Which of ``views`` (name, metrics) meet ``metrics[key] >= req`` (or ``<=``), in words."""
    have = [(n, d[key]) for n, d in views if d.get(key) is not None]
    met = [n for n, v in have if (v >= req if higher_is_better else v <= req)]
    missed = [n for n, _ in have if n not in met]
    if not missed:
        return "met on all of them"
    if not met:
        return "not met on any of them"
    return f"met on {' and '.join(met)}, not on {' and '.join(missed)}"


def _clock_only_difference(nest: dict[str, Any], rep: dict[str, Any]) -> str | None:
    """A sentence when a nested report's budget differs from the training report's in the time limit
    alone (``max_time_mins`` changes a result only where it cut TPOT's search); None otherwise."""
    a, b = dict(nest.get("budget") or {}), dict(rep.get("budget") or {})
    ta, tb = a.pop("max_time_mins", None), b.pop("max_time_mins", None)
    a.setdefault("selection", "inner-cv")
    b.setdefault("selection", "inner-cv")
    if a != b or ta == tb:
        return None
    bound = [f.get("tpot_clock_bound") for f in nest.get("folds") or []]
    if bound and all(x is False for x in bound):
        known = "no outer fold's search was clock-bound, so the figures stand for this budget too."
    elif any(x for x in bound):
        known = (
            f"{sum(bool(x) for x in bound)} outer fold(s) were clock-bound, so rerun it with this model's"
            " budget before relying on it."
        )
    else:
        known = (
            "this run predates the record of whether the clock cut a search, so that is not known: rerun it"
            " with this model's budget to be sure."
        )
    return (
        f"Made with `--max-time-mins {ta:g}`, where this model used {tb:g}; every other setting is the same."
        f" The time limit changes a result only where it cut TPOT's search: {known}"
    )


def _nested_section(file: Path, rep: dict[str, Any]) -> tuple[dict[str, Any] | None, list[str]]:
    """``(nested report or None, card lines)`` for ``nested_<structure>.json`` beside the card
    (:mod:`auscultate.estimators.nested`); a nested report made with other settings than ``rep`` is named, not used."""
    import json

    from .nested import matches
    from .train import REPEATED_KEYS

    if not file.is_file():
        return None, []
    try:
        nest = json.loads(file.read_text())
    except (OSError, ValueError) as exc:
        return None, ["", f"`{file.name}` could not be read ({exc}); rerun `python -m auscultate.estimators.nested`."]
    diff = matches(nest, rep)
    clock_note = _clock_only_difference(nest, rep) if diff == ["budget"] else None
    if diff and clock_note is None:
        return None, [
            "",
            f"`{file.name}` was made with other settings than this model (they differ in: {', '.join(diff)});"
            " its figures are not shown. Rerun it with this model's settings:"
            f" `{str(rep.get('command', '')).replace('auscultate.estimators.train', 'auscultate.estimators.nested', 1)}`.",
        ]
    folds = nest.get("folds") or []
    pool = nest.get("pooled") or {}
    lines = [
        "",
        f"### Nested patient-grouped {nest.get('outer_folds')}-fold CV of the whole training procedure",
        "",
        f"Command: `{nest.get('command')}`",
        "",
        *([clock_note, ""] if clock_note else []),
        "Each outer fold reruns the whole procedure on its training patients only: TPOT's search, the"
        " choice among its families and their averages, the fit. Its held-out patients are scored as the"
        " run time scores them. So every recording below is scored by a model whose making never saw its"
        " patient, and the pooled figures cover all of them. Outer fold assignment seed "
        + str(nest.get("fold_seed"))
        + f" (the grouped CV above starts at seed {int(rep.get('seed') or 0) + 1}; with the same seed the"
        " folds are the same).",
        "",
        "| metric | pooled out-of-fold | mean of folds | per fold |",
        "| --- | --- | --- | --- |",
    ]
    for key in REPEATED_KEYS:
        if pool.get(key) is None:
            continue
        per = ", ".join(_fmt(f.get(key)) for f in folds)
        lines.append(f"| {key} | {_fmt(pool.get(key))} | {_fmt(nest.get(f'{key}_mean'))} | {per} |")
    rpt = nest.get("repeated") or {}
    if int(rpt.get("n") or 1) > 1:
        lines += [
            "",
            f"Over {rpt['n']} fold assignments (seeds "
            + ", ".join(str(a.get("fold_seed")) for a in nest.get("assignments") or [])
            + "), pooled: "
            + "; ".join(
                f"{key} {rpt[key]['mean']:.4f} +- {rpt[key]['std']:.4f} ("
                + ", ".join(f"{v:.4f}" for v in rpt[key]["values"])
                + ")"
                for key in REPEATED_KEYS
                if isinstance(rpt.get(key), dict)
            )
            + ".",
        ]
    cands = [a.get("candidates_pooled") or [] for a in nest.get("assignments") or []]
    if cands and all(cands):
        # without real labels (lung) there is no AUC to show: the MAE alone
        shown: tuple[str, ...] = ("auc_real", "auc_crop4", "mae_degraded")
        if all(c.get("auc_real") is None for x in cands for c in x):
            shown = ("mae_degraded",)
        lines += [
            "",
            "What each of the selection's candidates would have given, had it been taken in every outer"
            " fold (each fitted as the chosen model was and scored on the same held-out patients; pooled"
            + (" AUC full / AUC 4 s crops / MAE" if len(shown) == 3 else " MAE on the degradations")
            + " per fold assignment):",
            "",
            "| candidate | " + " | ".join(f"assignment {i + 1}" for i in range(len(cands))) + " |",
            "| --- |" + " --- |" * len(cands),
        ]
        for c in range(min(len(x) for x in cands)):
            cells = [" / ".join(_fmt(x[c].get(k)) for k in shown) for x in cands]
            lines.append(f"| {cands[0][c].get('candidate')} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Chosen per outer fold (TPOT generations reached): "
        + "; ".join(
            f"{f['fold']}: {' + '.join(f.get('chosen') or []) if isinstance(f.get('chosen'), list) else f.get('chosen')}"
            f" ({f.get('tpot_generations_reached')}{', clock-bound' if f.get('tpot_clock_bound') else ''})"
            for f in folds
        )
        + ".",
    ]
    if nest.get("pooled_reliability"):
        lines += [
            "",
            "Reliability on real labels (nested, pooled out-of-fold):",
            "",
            "| score bin | n | mean score | share labelled good |",
            "| --- | --- | --- | --- |",
        ]
        for r in nest["pooled_reliability"]:
            lines.append(
                f"| {r['lo']:.1f}-{r['hi']:.1f} | {r['n']} | {_fmt(r['mean_score'])} | {_fmt(r['frac_good'])} |"
            )
    return nest, lines


TRIED = {
    "heart": [
        "Measured with a fixed ExtraTrees (or logistic) model on cached features, 25 % patient split and"
        " patient-grouped 5-fold CV (pooled out-of-fold AUC / MAE on degradations), against 0.870 / 0.084"
        " for the same fixed model on the previous features:",
        "* weighting the real labelled rows x2, x4, x8: AUC 0.867-0.869, MAE 0.090-0.107 (worse);",
        "* 4 extra random 3-6 s crops per PASCAL recording as training rows: AUC 0.848 (worse; a crop of a"
        " 'noisy' recording is often clean, so the crops add label noise); not kept;",
        "* blending with a logistic model fitted on the real labels only, `(1-w) reg + w (0.25 + 0.55 p)`:"
        " w 0.2-0.5 gives AUC 0.878-0.885 but MAE 0.104-0.150; a gated blend likewise; not kept;",
        "* stacking the (cross-fitted) logistic probability as an extra regressor input: AUC 0.868-0.875,"
        " MAE 0.077-0.093; not kept (no AUC gain worth a custom estimator);",
        "* new features: windowed periodicity, beat regularity, envelope peak-interval CV, high-frequency"
        " burst share, tonal lines, in-band tilt: AUC about unchanged (0.865-0.872); frame-wise percentiles"
        " of the >250/600/1000 Hz power shares: no gain (not kept); `lost_frac` (clipping/dropout share):"
        " MAE 0.084 -> 0.079, AUC 0.865 -> 0.872 (kept);",
        "* SNR of the degradations measured inside the heart band instead of over the whole signal: AUC"
        " 0.858, MAE 0.088 (no gain; not kept).",
        "",
        "Later study (fixed ExtraTrees of the previous card, pooled out-of-fold over patient-grouped 5-fold"
        " CV, mean of 5 fold assignments; AUC full / AUC 4 s crops / MAE degradations; baseline on the 61"
        " earlier features 0.860 / 0.840 / 0.0815):",
        "* where the errors were: AUC 0.93 between PASCAL *normal* and *noisy normal*, but 0.70 between"
        " *murmur* and *noisy murmur*; clean murmur recordings scored 0.54 on average, clean normal ones"
        " 0.68, noisy ones 0.43-0.46. A murmur's 100-600 Hz energy looked like noise to the model (a"
        " clinical hazard too: the exam would steer away from where a murmur is loudest);",
        "* log-mel (32 bands) and MFCC statistics, spectral flux and contrast (185 values): logistic AUC"
        " 0.79 alone, no gain with the others; not kept;",
        "* broadband-click statistics of the short-time spectrum (`hf_*`, `mid_q95_spread`,"
        " `lf_q95_spread`): 0.866-0.873; alone, `hf_peak_ratio_800_1600` (loudest 800-1600 Hz frame over"
        " loudest 25-200 Hz frame) has AUC 0.85 on full recordings and 0.84 on 4 s crops;",
        "* band-wise envelope periodicity at the heart cycle and band synchrony (`bandper_*`, `sync_*`):"
        " 0.880 / 0.871 / 0.0813; with the click statistics 0.894 / 0.886 / 0.0817; plus spectro-temporal"
        " periodicity (`st_periodicity_*`): 0.896 / 0.894 / 0.0809; the same 27 features as implemented"
        " in `features.py`: **0.899 / 0.894 / 0.0808** (kept); murmur-vs-noisy-murmur AUC 0.70 -> 0.78;",
        "* synchronous-average explained variance per band and lagged band cross-correlation: no further"
        " gain (0.892); real rows weighted x2 with the new features: AUC 0.893, MAE 0.086; CirCor's weak"
        " labels as training rows (`Unknown` with segmented fraction < 0.3 -> 0.25, decided with >= 0.6 ->"
        " 0.8): AUC 0.891, MAE 0.078; not kept;",
        "* the pipeline TPOT then picked on these features (HistGradientBoosting) against the earlier"
        " ExtraTrees, both refit on the same folds over 5 fold assignments: AUC 0.886 +- 0.016 vs 0.898 +-"
        " 0.005, crops 0.872 vs 0.898, MAE 0.0813 vs 0.0812. TPOT's objective is the MAE alone, which"
        " cannot tell them apart; the ranking of real recordings is not part of it.",
        "",
        "Model selection study (same 88 features; pooled out-of-fold over 5 fold assignments of the"
        " patient-grouped 5-fold CV; AUC full / crops / MAE):",
        "* real rows weighted x3 (ExtraTrees) or x3, x6 (HistGradientBoosting): 0.894 / 0.903 / 0.087,"
        " 0.888 / 0.897 / 0.082, 0.889 / 0.896 / 0.083; not kept (MAE worse, AUC no better);",
        "* the unweighted mean of the HistGradientBoosting and ExtraTrees pipelines above: 0.901 / 0.895 /"
        " 0.078, the first hint that averaging families helps; this led to `select_model` (TPOT's best"
        " pipeline per family and their averages, chosen on the training patients' inner CV by real-label"
        " AUC within 5 % of the lowest MAE). With it, the members of the chosen 4-family average alone"
        " and in part: ExtraTrees 0.895 / 0.897 / 0.079, ExtraTrees + RandomForest + HistGradientBoosting"
        " 0.893 / 0.893 / 0.080; every variant lies within 0.886-0.901: a plateau on these features;",
        "* where the plateau comes from (pooled out-of-fold, ExtraTrees): AUC by recording length 0.75"
        " under 3 s (37 recordings), 0.81 for 3-6 s (49), 0.95 for 6-10 s (40), 0.97 over 10 s (42); short"
        " noisy recordings score 0.51 on average against 0.36-0.39 for long ones. Short degraded crops"
        " (30 % of copies 1.5-4 s long) in training: 0.888 / 0.896 / 0.085, worse; not kept.",
        "",
        "Where the real labels and the graded degradations disagree (same 88 features, pooled"
        " out-of-fold over 5 fold assignments, AUC full / crops / MAE; the chosen 4-family average on all"
        " training rows: 0.890 / 0.895 / 0.078; AUC as `auc_real`, the flagged recording at 0):",
        "* an ExtraTrees model trained on the real labelled rows alone (full recordings and 4 s crops):"
        " 0.906 / 0.910, and +- 0.002 over fold assignments, but MAE 0.188 on degradations it never saw;"
        " with the simulator rows too 0.903 / 0.907 / 0.162. The same ExtraTrees on all rows: 0.892 /"
        " 0.893 / 0.079. The degraded rows, not the hyperparameters, cost about 0.015 of real-label AUC;",
        "* real and simulator rows plus one degradation kind at a time (ExtraTrees, 3 fold assignments): ambient 0.906, hum 0.907,"
        " muffle 0.906, dropout 0.905, clip 0.900, real noise 0.898, rub 0.892: rub and real-noise copies"
        " pull the ranking of real recordings away from PASCAL's labels most;",
        "* the 4-family average trained without rub and real-noise copies: 0.903 / 0.906 / 0.092 (MAE"
        " measured on all 7 kinds); with 30 % of them kept: 0.901 / 0.909 / 0.084. Checked on the"
        " training patients only (the split's test patients removed): 0.883 -> 0.894 and 0.889, within"
        " the +- 0.011-0.015 spread over fold assignments; not kept: the evidence does not separate from"
        " noise, and the model would be blind to two kinds of noise an exam meets;",
        "* real-only classifier and regressor combined after the fact, `r (1 + a (2p - 1))` or"
        " `min(r, 0.25 + 0.55 p)`: 0.901 / 0.906 / 0.093 (a = 0.2) and 0.910 / 0.918 / 0.106; a monotone"
        " boosted blend of (r, p) fitted on all rows: 0.889-0.899 with MAE 0.081-0.102; the probability as"
        " a stacked input to the regressor: 0.890 / 0.904 / 0.078; weighting real rows x5, x15"
        " (ExtraTrees): 0.897 / 0.897 / 0.094-0.100; real-labelled random 1.5-4 s crops as extra rows:"
        " 0.889 / 0.894 / 0.084. Each trades the degradation MAE for AUC or gains nothing; not kept;",
        "* a friction-like rub instead (50-300 ms bursts, 1-5 /s, 150-1800 Hz), corpus rebuilt: 0.880 /"
        " 0.888 / 0.081, worse; not kept.",
        "* the lung model's training-only augmented copies (`--n-augment`, recoloured up to +-9"
        " dB/octave), 3 assignments: 6 per source 0.886 / 0.900 / 0.066, 18 per source 0.877 / 0.886 /"
        " 0.058 (without: 0.887 / 0.891 / 0.078). The MAE improves, the real-label AUC, this model's open"
        " target, does not: more degraded rows pull the score further from PASCAL's labels. Heart keeps"
        " `--n-augment 0`. The 6 augmented copies (all kinds) with the evaluated rub and real-noise copies"
        " left out of training, 5 assignments: 0.900 / 0.905 / 0.069 against 0.890 / 0.895 / 0.078 for"
        " this model on the same harness. Not kept: the kinds to leave out were chosen on these same"
        " recordings (the per-kind study above), so 0.900 is not independent evidence for the 0.90 target."
        " Made as a nested choice instead (per outer fold, among these rows, the committed ones and all"
        " augmented copies, by `select_model`'s rule on the training patients' inner folds), 2"
        " assignments: 0.891 and 0.887 pooled. The rule picks the lowest-MAE rows, and the inner AUCs of"
        " the three differ by about 0.01, inside the spread between folds.",
        "",
        "Scoring by windows (the committed 4-family average fixed, fitted on whole-recording rows as"
        " always; pooled out-of-fold over the same 5 fold assignments; AUC full / crops / MAE; whole"
        " recordings 0.890 / 0.895 / 0.078):",
        "* a recording scored by its 3 s windows (every 3 s, the last ending at the recording's end,"
        " pre-processed once over the whole recording), aggregated by the mean 0.897 / 0.897 / 0.078,"
        " the median 0.899 / 0.897 / 0.079, the lower quartile **0.905 / 0.896 / 0.081**, the minimum"
        " 0.903 / 0.895 / 0.086; the lower quartile averaged with the whole-recording score 0.901 / 0.899"
        " / 0.078. The lower quartile gained on every one of the 5 assignments (+0.010 to +0.019 over the"
        " same folds). Reading: PASCAL's *noisy* recordings are noisy in part (a cry, a knock, a few"
        " seconds of rub), and one feature vector of the whole recording averages that part away;"
        "* as a nested choice, to check that the training patients alone would choose it (per outer fold,"
        " among whole recordings, mean, lower quartile and minimum of 3 s windows every 1.5 s, each window"
        " pre-processed on its own, by `select_model`'s rule on the training patients' inner folds, 3"
        " assignments): the lower quartile was chosen in 13 of 15 outer folds, pooled 0.902, 0.888, 0.899"
        " against 0.894, 0.882, 0.884 for whole recordings. The same nested choice with the windows as"
        " kept (every 3 s, pre-processed once), 5 assignments: the lower quartile in 23 of 25 outer folds"
        " (whole recordings and the mean once each), pooled 0.901, 0.897, 0.900, 0.908, 0.911 (mean"
        " 0.903) against 0.894, 0.882, 0.884, 0.893, 0.897 (0.890) for whole recordings. Kept: the heart"
        " model scores by the lower quartile of 3 s windows (`--window-seconds 3 --window-quantile 0.25`,"
        " the heart default).",
        "",
        "The selection rule (nested CV of the whole procedure, which scores every candidate of every outer"
        " fold's selection on the held-out patients; the previous rule's runs, fold assignment seeds 1, 2,"
        " 3; pooled AUC full): chosen by the inner-CV rule (highest real-label AUC within 5 % of the lowest"
        " MAE) 0.896 / 0.895 / 0.879; TPOT's own best family 0.903 / 0.902 / 0.872; the average of the best"
        " 4 families 0.9005 / 0.9029 / 0.894. The inner-CV AUC rests on about 100 real recordings per outer"
        " fold and mostly picks noise: the fixed average beat it on all 3 assignments (+0.005 to +0.015)."
        " Kept: `--selection average`, the heart default (lung keeps the lowest inner MAE). It was chosen"
        " after seeing these held-out figures, so they are no independent evidence for it; averaging is"
        " the usual fix for a choice made on too few labels. Rerun with this rule and the 15-minute budget"
        " (the nested section above, 4 fold assignments run two at a time and merged): 0.8999, 0.9043,"
        " 0.8945 and 0.9064, mean 0.9013 +- 0.0046; seed 4 had not been looked at when the rule was fixed,"
        " nor seed 5, run a session later: 0.9124 (95 % patient-bootstrap interval [0.859, 0.960]); over"
        " the 5, 0.9035 +- 0.0060.",
        "",
        "Window rows as training rows (the committed 4-family average fixed, 5 assignments, AUC full /"
        " crops / MAE, against 0.905 / 0.896 / 0.081): the 3 s windows of the degraded recordings whose"
        " degradation is uniform in time (ambient, hum, muffle, clip) and of the simulator's, each with"
        " its recording's label: 0.906 / 0.893 / 0.073; with the episodic kinds too (real noise, rub,"
        " dropout, where a window need not carry the recording's level): 0.889 / 0.889 / 0.067; the"
        " windows of the real recordings labelled clean (whose parts are clean too) alone: 0.898 / 0.903 /"
        " 0.078, with the uniform kinds' and the simulator's: 0.901 / 0.902 / 0.071. The MAE"
        " improves, the real-label AUC does not; not kept yet (the MAE target is met; it would need its own"
        " nested check).",
        "",
        "Where the plateau's errors lie, and three more tries (the committed 4-family average fixed, pooled"
        " out-of-fold over the same 5 fold assignments, AUC full / crops / MAE against 0.905 / 0.896 /"
        " 0.081):",
        "* misranked pairs (first assignment): half of them (338 of 677) involve the 22 poor recordings of"
        " 3-6 s, which score 0.48 on average against 0.33-0.38 for longer poor ones; good recordings score"
        " 0.62-0.65 at every length;",
        "* other window rules for scoring (windows of 1.5-4 s every 0.5-1 s, aggregated by the minimum,"
        " the 0.1, 0.25 or 0.5 quantile): 2 s every 1 s at the 0.1 quantile 0.907 / 0.891 / 0.092, 2 s"
        " every 0.5 s at 0.1 0.904 / 0.886 / 0.094, 3 s every 1 s at 0.25 0.901 / 0.896 / 0.081, 1.5 s"
        " 0.79-0.82, 4 s 0.890-0.896; none beats the committed 3 s every 3 s at 0.25 on both targets;",
        "* multiple-instance rows: each poor training recording's lowest-scoring 3 s window as an extra"
        " row with its label: 0.903 / 0.899 / 0.084; with every window of the clean ones too: 0.897 /"
        " 0.903 / 0.082;",
        "* keeping the 25, 40 or 60 features an ExtraTrees model of the training fold ranks first:"
        " 0.895 / 0.880 / 0.080, 0.899 / 0.890 / 0.080, 0.901 / 0.892 / 0.080.",
        "",
        "None is kept: each lies within the +-0.007 spread over fold assignments, and the 95 % interval of"
        " the pooled AUC over these 111 patients is about +-0.05 wide.",
    ],
    "lung": [
        "Measured with a fixed ExtraTrees model on cached features, leave-one-patient-out CV (pooled"
        " out-of-fold MAE; the same fixed model on the previous features and corpus: 0.163 pooled, 0.138"
        " mean of folds):",
        "* `dropout_frac` fixed (its median reference made a mostly-dropped recording score near 0) and"
        " new level detectors (`tonal_prom`/`tonal_share` for hum, `hf_burst_share` for rub,"
        " `hi_band_loss` for muffling): 0.163 -> 0.145 (with 24 copies per crop);",
        "* 48 degraded copies per 7 s of source instead of 12: 0.145 -> 0.120; 96: no further gain;",
        "* only the level detectors as inputs (`--features detectors`, dropping absolute spectral shape"
        " that reads the chest piece): 0.120 -> 0.096;",
        "* degrading at the 4 kHz working rate (white noise of `muffle` made at 44.1 kHz lost ~10 dB when"
        " resampled): muffle MAE 0.16 -> 0.085;",
        "* `lost_frac`: 0.096 -> 0.087 (clip 0.079 -> 0.058, dropout 0.092 -> 0.074);",
        "* SNR measured inside the 200-1000 Hz band (all additive kinds, or real noise only): worse (0.131"
        " and 0.110 with detectors), not kept; stronger device recolouring (tilt +-1.0, +-1.5): split"
        " better, CV unchanged, not kept; HistGradientBoosting, additive HGB, KNN, SVR, RF: no better than"
        " ExtraTrees; balancing patients' weights: no change.",
        "* per-kind MAE that remains high: real noise (heart over lung) 0.13-0.14 and ambient 0.10.",
        "* the heart model's beat-synchrony and click features (27, added later) as extra lung inputs:"
        " leave-one-patient-out MAE 0.095 -> 0.107 (all), 0.119 (click statistics), 0.095 (periodicity"
        " ones); not used by the lung model.",
        "* of those, the heart-leak detectors only (periodicity of the 25-100 and 100-200 Hz envelopes at"
        " the heart cycle, `bandper_25_100_*`, `bandper_100_200_*`): mean of folds 0.081 -> 0.075, pooled"
        " 0.093 -> 0.086, real noise (heart over lung) 0.139 -> 0.120 (kept, in `LUNG_DETECTORS`); adding"
        " breathing periodicity (`inband_mod_breath`, `periodicity_lung`, `acf_max_lung`, `sdr_lung`),"
        " `sync_200_400` or `st_periodicity_hr` on top: 0.074-0.079, no gain; not kept;",
        "* random device equalisation of the sources (smooth gain over 25-3200 Hz, sd 4 or 8 dB per octave"
        " point, optionally a steep low-pass at 0.8-2 kHz) on top of the tilt: mean of folds 0.079-0.084"
        " against 0.081 (within noise); not kept. Patient 104 is the only Litt3200 patient (6 of the 10"
        " recordings, almost no power above 1.5 kHz) and 105 the only tracheal recording (most power at"
        " 1-1.5 kHz): leave-one-patient-out asks the model about a device it has never heard;",
        "* averaging ExtraTrees with HistGradientBoosting or RandomForest: 0.076-0.077 against 0.075 for"
        " ExtraTrees alone (`select_model` keeps the lowest inner-CV MAE for lung);",
        "* TPOT budget, with the heart-leak detectors and leave-one-patient-out inner folds (split / mean of"
        " folds / pooled / pooled over 5 assignments): `--generations 8 --population 16` chose RandomForest"
        " + ExtraTrees, 0.104 / 0.077 / 0.088 / 0.088; `--generations 20 --population 24` (this budget;"
        " all 20 generations started within the time limit) chose ExtraTrees, 0.104 / 0.070 / 0.081 /"
        " 0.082 before the augmented copies below; the same"
        " budget cut at 15 min by `--max-time-mins` 0.104 / 0.072 / 0.082 / 0.084.",
        "* training-only augmented copies (`--n-augment`), the ExtraTrees pipeline above fixed, scored"
        " leave-one-patient-out on an independent evaluation corpus (seed 7, 144 copies per crop, +-3"
        " dB/octave): without them 0.084; 96 more copies at +-3 dB/octave 0.077, 144 more 0.081; 96 at"
        " +-9 dB/octave 0.067-0.070 (two draws), +-12 dB/octave 0.069, 192 copies at +-9 dB/octave 0.067;"
        " simulator Spearman 0.98 throughout. Kept: 96 at +-9 dB/octave (`AUGMENT_TILT`). Recolouring"
        " the evaluated copies at +-9 dB/octave as well (the earlier trial above) makes the test itself"
        " harder: 0.075 on those copies with 96 per crop. With the same TPOT search refitted on them"
        " (the previous model): split 0.104 -> 0.088, mean of folds 0.070 -> 0.057, pooled 0.081 -> 0.067,"
        " over 5 assignments 0.082 -> 0.067 +- 0.0005; simulator sweep Spearman 0.977; the model file grows"
        " from 2.5 to 6.9 MB (deeper trees), scoring time about the same;",
        "* reproducing the model: the previous one (MinMaxScaler + ExtraTrees, figures just above) was made"
        " by an earlier version of the code, and its command no longer gave it. This model is what the"
        " command gives now. Three runs chose the same pipeline, with identical trees and figures: one at"
        " `--max-time-mins 40` beside another job, two at 120 side by side on the 2 cores (73 min each, no"
        " pipeline cut by the clock or timed out). Split 0.088 -> 0.090, mean of folds 0.057 ->"
        " 0.058, pooled 0.067 both, over 5 assignments 0.0668 -> 0.0677 +- 0.0007, simulator sweep Spearman"
        " 0.977 -> 0.982, model file 6.9 -> 4.6 MB. The limit is now 120 min so that the generations, not"
        " the clock, end the search on a slower or busier machine.",
    ],
}


def _db_per_octave(tilt: float) -> str:
    """The largest spectral tilt of :func:`auscultate.estimators.degrade.recolor` (``|H| ~ f ** tilt``) in dB/octave."""
    return f"{20 * tilt * math.log10(2):.0f}"


def _search_sentence(sel: dict[str, Any]) -> str:
    """Whether the generations or the clock ended TPOT's search (see ``auscultate.estimators.train.search_record``)."""
    if "tpot_generations_reached" not in sel:
        return ""
    out = f" TPOT evaluated {sel['tpot_generations_reached']} of {sel['tpot_generations_asked']} generations"
    if "tpot_clock_bound" not in sel:  # a report from before the clock was checked pipeline by pipeline
        return (
            out
            + " (fewer would mean `--max-time-mins` stopped it: the result would then depend on machine speed)."
        )
    cut, timeouts = sel.get("tpot_unevaluated_by_clock", 0), sel.get("tpot_eval_timeouts", 0)
    if not sel["tpot_clock_bound"]:
        return (
            out
            + "; no pipeline was left unevaluated by `--max-time-mins` or timed out, so the machine's speed did not shape the search."
        )
    return (
        out + f"; `--max-time-mins` left {cut} pipeline(s) unevaluated and {timeouts} timed out, so **the"
        " machine's speed shaped this search**: a rerun on a faster or slower machine can pick other"
        " pipelines. Raise `--max-time-mins` until none is cut."
    )


def _selection_lines(sel: dict[str, Any], n_augment: int = 0) -> list[str]:
    """The model-selection table: TPOT's best pipeline per regressor family and their averages, scored
    by the inner patient-grouped CV on the training patients only."""
    gens = _search_sentence(sel)
    if n_augment:
        gens += (
            " TPOT's search and this table use the training rows without the augmented copies; the"
            " chosen model was then refit with them."
        )
    if not sel.get("candidates"):
        return [f"Model selection: {sel.get('rule', 'TPOT pick')}.{gens}", ""] if sel else []
    out = [
        "### Model selection (training patients only)",
        "",
        "TPOT ranks pipelines by inner-CV MAE alone. The best pipeline of each of its best regressor"
        " families, and the unweighted averages of the best 2, 3, ... families, were refit on TPOT's"
        " inner patient-grouped folds; out-of-fold MAE over all training rows and AUC against the real"
        f" good/poor labels of the training patients. Rule: {sel['rule']}. Chosen:"
        f" **{' + '.join(sel['chosen'])}**.{gens}",
        "",
        "| candidate | inner-CV MAE | inner-CV AUC (real labels) |",
        "|---|---|---|",
    ]
    for c in sel["candidates"]:
        mark = " (chosen)" if c["families"] == sel["chosen"] else ""
        out.append(f"| {' + '.join(c['families'])}{mark} | {_fmt(c['mae'])} | {_fmt(c.get('auc'))} |")
    return [*out, ""]


def _fmt(v: Any) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return f"{v:.4f}"
    return str(v)


def write_model_card(path: Path, rep: dict[str, Any]) -> None:
    """Write the markdown card for a training report from :func:`auscultate.estimators.train.train`."""
    s = rep["structure"]
    m, lin, con = rep["model"], rep["baseline_linear"], rep["baseline_constant"]
    nested, nested_lines = _nested_section(Path(path).parent / f"nested_{s}.json", rep)
    keys = [
        "auc_real",
        "auc_real_scorable",
        "n_real_flagged",
        "auc_crop4",
        "auc_real_normal",
        "auc_real_murmur",
        "mae_real",
        "mae_degraded",
        "auc_weak_circor",
        "spearman_weak_segfrac",
        "spearman_sim_sweep",
        "mae_sim_sweep",
        "spearman_sim_mixed",
        "mae_sim",
        "n_real",
        "n_crop4",
        "n_degraded",
    ]
    win = rep.get("windows")
    lines = [
        f"# Model card: {s} sound-quality estimator",
        "",
        f"File: `estimators/models/{s}.joblib` (joblib dict; `pipeline` is a fitted scikit-learn Pipeline or",
        "an unweighted VotingRegressor of Pipelines; it loads without TPOT). Output: quality in [0, 1]",
        "(clipped); flags `silent`, `clipped`, `too_short` give 0.",
        *(
            [
                "",
                f"Scored by windows: a recording's quality is the {win['quantile']:g} quantile of the scores of"
                f" its {win['seconds']:g} s windows (one every {win['hop']:g} s, the last ending at the",
                f"recording's end; a recording of at most {win['seconds']:g} s is scored whole). It is"
                " pre-processed once; each window's features are computed on its slice. The model is fitted"
                " on whole-recording rows; every figure below scores recordings by windows, as the run time"
                " does (`meta['windows']` in the model file).",
            ]
            if win
            else []
        ),
        "",
        "## How it was made",
        "",
        f"Command: `{rep['command']}`",
        "",
        f"Model (chosen from TPOT's search, see *Model selection*): `{rep['pipeline']}`",
        "",
        *_selection_lines(rep.get("selection") or {}, int(rep.get("n_augment") or 0)),
        f"Budget: {rep['budget']}, seed {rep['seed']}. The paper used generations 100, population 100",
        "(`--paper-budget`).",
        "",
        "Pre-processing: resample to 4 kHz, spectral-gating noise reduction (noisereduce, stationary,",
        f"n_fft 256), zero-phase Butterworth band-pass ({'50-250' if s == 'heart' else '200-1000'} Hz).",
        "",
        "Features computed (formulas and sources in `estimators/features.py`): "
        + ", ".join(f"`{n}`" for n in FEATURE_NAMES),
        "",
        "Features this model uses: "
        + (
            "all of them."
            if list(rep.get("features_used", FEATURE_NAMES)) == list(FEATURE_NAMES)
            else ", ".join(f"`{n}`" for n in rep["features_used"])
            + " (`--features detectors`: the degradation level detectors only; the absolute spectral"
            " shape features read the ICBHI chest piece more than the quality, see `LUNG_DETECTORS`)."
        ),
        "",
        "## Training data and labels",
        "",
    ]
    if s == "heart":
        lines += [
            "* **Real labels**: PASCAL set_b clean (`normal`, `murmur`) -> 0.8, noisy (`noisynormal`,",
            "  `noisymurmur`) -> 0.25; set_a `artifact` -> 0.25, `normal` -> 0.8. Full recordings and centre 4 s crops.",
            "* **Graded degradations** (continuous labels `0.8 * (1 - level)`): PASCAL-clean set_b and CirCor",
            "  recordings with a decided murmur label and segmented fraction >= 0.6, degraded by real noise",
            "  (ICBHI lung sounds = breath over heart; PASCAL set_a artifact recordings), pink ambient noise, rub,",
            "  motor hum, clipping, muffling, dropout (`estimators/degrade.py`).",
            "* **Weak labels (evaluation only)**: CirCor `Murmur = Unknown` and `segmented_fraction`.",
        ]
    else:
        lines += [
            "* **No real lung quality labels** are at hand. ICBHI 2017 recordings are taken as clean sources",
            "  (quality 0.8) and **graded degradations** of them give continuous labels `0.8 * (1 - level)`: real",
            "  noise (PASCAL clean heart recordings = heart over lung), pink ambient noise, rub, motor hum,",
            "  clipping, muffling, dropout. Degraded copies are made at the 4 kHz working rate (44.1 kHz",
            "  sources are resampled first).",
        ]
    if rep.get("n_augment"):
        lines += [
            f"* **Augmented copies (training only)**: {rep['n_augment']} more degraded copies per source crop,",
            f"  recoloured up to +-{_db_per_octave(AUGMENT_TILT)} dB/octave (the evaluated copies:"
            f" +-{_db_per_octave(DEVICE_TILT)} dB/octave), from their own random",
            "  stream. Every model, the split's and each CV fold's, trains on its training patients' copies;",
            "  none is ever scored, so every figure below is on the same copies as without them.",
        ]
    lines += [
        "* **Simulator** recordings (`auscultate.adapters.sim.sound.synthesize`): label `quality * force_factor(force)`,",
        "  0 without contact.",
        "",
        f"Split: by patient, 25 % of patients of each dataset held out (seed {rep['seed']}).",
        f"Train rows {rep['n_train_rows']}: {rep['train_counts']}.",
        f"Test rows {rep['n_test_rows']}: {rep['test_counts']}.",
        "",
        "Data hashes (sha256; `SHA256SUMS` covers every file of the bundle):",
        "",
    ]
    lines += [f"* `{k}`: `{v}`" for k, v in rep["data_hashes"].items()]
    lines += [
        "",
        "## Held-out metrics (patients not trained on)",
        "",
        "| metric | model | linear (StandardScaler+RidgeCV) | constant |",
        "| --- | --- | --- | --- |",
    ]
    for k in keys:
        if k in m or k in lin:
            lines.append(f"| {k} | {_fmt(m.get(k))} | {_fmt(lin.get(k))} | {_fmt(con.get(k))} |")
    cvr = rep.get("group_cv") or {}
    if cvr.get("folds"):
        lines += [
            "",
            f"### Patient-grouped {cvr['k']}-fold cross-validation of the same pipeline (refit per fold)",
            "",
            "| metric | mean | std | per fold |",
            "| --- | --- | --- | --- |",
        ]
        for key in CV_KEYS:
            if cvr.get(f"{key}_mean") is None:
                continue
            per = ", ".join(_fmt(f.get(key)) for f in cvr["folds"])
            lines.append(f"| {key} | {_fmt(cvr[f'{key}_mean'])} | {_fmt(cvr[f'{key}_std'])} | {per} |")
    if m.get("mae_degraded_by_kind"):
        lines += [
            "",
            "MAE on degradations by kind (model): "
            + ", ".join(f"{k} {v:.3f}" for k, v in m["mae_degraded_by_kind"].items()),
        ]
    if m.get("reliability"):
        lines += [
            "",
            "### Reliability on real labels (held-out)",
            "",
            "| score bin | n | mean score | share labelled good |",
            "| --- | --- | --- | --- |",
        ]
        for r in m["reliability"]:
            lines.append(
                f"| {r['lo']:.1f}-{r['hi']:.1f} | {r['n']} | {_fmt(r['mean_score'])} | {_fmt(r['frac_good'])} |"
            )
    lines += [
        "",
        "### Permutation importance (held-out rows, increase in MAE when a feature is shuffled)",
        "",
        "| feature | mean | std |",
        "| --- | --- | --- |",
    ]
    for name, mean, std in rep["importance"]:
        lines.append(f"| {name} | {mean:.4f} | {std:.4f} |")
    cv_ = rep.get("group_cv") or {}
    pool = cv_.get("pooled") or {}
    if cv_.get("pooled_reliability"):
        lines += [
            "",
            "### Reliability on real labels (pooled out-of-fold, grouped CV: every recording scored by a"
            " model that did not train on its patient)",
            "",
            "| score bin | n | mean score | share labelled good |",
            "| --- | --- | --- | --- |",
        ]
        for r in cv_["pooled_reliability"]:
            lines.append(
                f"| {r['lo']:.1f}-{r['hi']:.1f} | {r['n']} | {_fmt(r['mean_score'])} | {_fmt(r['frac_good'])} |"
            )
    if pool.get("mae_degraded_by_kind"):
        lines += [
            "",
            "MAE on degradations by kind (pooled out-of-fold, grouped CV): "
            + ", ".join(f"{k} {v:.3f}" for k, v in pool["mae_degraded_by_kind"].items()),
        ]
    lines += nested_lines
    lines += ["", "## Targets (issue 4) and where this model stands", ""]

    rpt = cv_.get("repeated") or {}

    def _rep(key: str) -> str:
        r = rpt.get(key)
        return f"{r['mean']:.4f} +- {r['std']:.4f}" if isinstance(r, dict) else "n/a"

    npool = (nested or {}).get("pooled") or {}
    nrpt = (nested or {}).get("repeated") or {}
    n_nested = int(nrpt.get("n") or 1)

    def _nested_cell(key: str) -> str:
        """The nested CV's pooled figure (first fold assignment), and its mean +- std over all of them."""
        r = nrpt.get(key)
        first = _fmt(_with_interval(npool.get(key), (nested or {}).get("pooled_intervals"), key))
        if n_nested > 1 and isinstance(r, dict):
            return f"{first} ({r['mean']:.4f} +- {r['std']:.4f})"
        return first

    def _t(label: str, req: str, key: str) -> tuple[str, str, Any, Any, Any, str, Any]:
        return (
            label,
            req,
            _with_interval(m.get(key), rep.get("model_intervals"), key),
            cv_.get(f"{key}_mean"),
            _with_interval(pool.get(key), cv_.get("pooled_intervals"), key),
            _rep(key),
            _nested_cell(key),
        )

    sim = m.get("spearman_sim_sweep")
    targets = (
        [
            _t("AUC good/poor, full recordings", ">= 0.90", "auc_real"),
            _t(
                "AUC good/poor, full recordings the estimator scores (flagged ones left out)",
                "(>= 0.90)",
                "auc_real_scorable",
            ),
            _t("AUC good/poor, 4 s crops", ">= 0.82", "auc_crop4"),
            _t("MAE graded degradations", "<= 0.0945", "mae_degraded"),
            ("Spearman on simulator sweep", ">= 0.8", sim, None, None, "n/a", None),
        ]
        if s == "heart"
        else [
            _t("MAE graded degradations", "<= 0.0733", "mae_degraded"),
            ("Spearman on simulator sweep", ">= 0.8", sim, None, None, "n/a", None),
        ]
    )
    ncol = (
        (
            " nested CV of the whole procedure, pooled"
            + (f" (first assignment; mean +- std over {n_nested})" if n_nested > 1 else "")
            + " |"
        )
        if nested
        else ""
    )
    lines += [
        "| target | required | held-out split (25 % of patients) | grouped CV, mean of folds |"
        f" grouped CV, pooled out-of-fold | pooled, mean +- std over {rpt.get('n', 'n/a')} fold"
        f" assignments |{ncol}",
        "| --- | --- | --- | --- | --- | --- |" + (" --- |" if nested else ""),
    ]
    lines += [
        f"| {a} | {b} | {_fmt(c)} | {_fmt(d)} | {_fmt(e)} | {r} |"
        + (f" {n if isinstance(n, str) else _fmt(n)} |" if nested else "")
        for a, b, c, d, e, r, n in targets
    ]
    if rep.get("model_intervals") or cv_.get("pooled_intervals"):
        lines += ["", INTERVALS_NOTE]
    lines += ["", _limits(s, rep, nested), "", "### What was tried for issue 4's targets", ""]
    lines += TRIED[s]
    lines += ["", "## Package versions", ""]
    lines += [f"* {k} {v}" for k, v in rep["versions"].items()]
    lines += ["", "## Data licenses and attribution", "", LICENSES]
    Path(path).write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> int:
    """Re-render ``MODEL_CARD_<structure>.md`` from ``report_<structure>.json`` (no retraining)."""
    import json
    import sys

    args = sys.argv[1:] if argv is None else argv
    if len(args) != 2:
        print("usage: python -m auscultate.estimators.card REPORT.json CARD.md", file=sys.stderr)
        return 2
    write_model_card(Path(args[1]), json.loads(Path(args[0]).read_text()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
