"""Model cards: :func:`render_card` renders the card of a training report (intended use, data, metrics
with intervals, limitations, how to retrain, licenses) and :func:`render_details` the figure tables
behind it, both pure; :func:`write_model_card` writes them (``MODEL_CARD_<structure>.md``,
``DETAILS_<structure>.md``). The experiment diary is ``models/STUDIES_<structure>.md``, which the card
links to. Re-render the committed cards without retraining::

    python -m auscultate.estimators.card estimators/models/report_heart.json estimators/models/MODEL_CARD_heart.md
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from .corpus import AUGMENT_TILT, DEVICE_TILT
from .evaluate import CV_KEYS, REPEATED_KEYS
from .features import FEATURE_NAMES
from .provenance import matches

__all__ = ["render_card", "render_details", "write_model_card", "main"]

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
            "The real good/poor labels are binary (PASCAL), so their mapping to 0.8/0.25 is"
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
            " model-selection study (STUDIES_heart.md), AUC was 0.75 under 3 s and 0.81 for 3-6 s, against 0.95-0.97 for"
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
        "No real lung quality labels exist here: the score is learnt from degradations of"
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


def _nested_command(rep: dict[str, Any]) -> str:
    """The training report's command as the nested CV's (same options)."""
    return str(rep.get("command", "")).replace(
        "auscultate.estimators.train", "auscultate.estimators.nested", 1
    )


def _nested_section(
    nest: dict[str, Any] | None,
    rep: dict[str, Any],
    name: str,
    error: str | None = None,
    details: str = "DETAILS.md",
) -> tuple[dict[str, Any] | None, list[str], list[str]]:
    """``(nested report or None, card lines, details lines)`` for a nested report (``name``: its file
    name, :mod:`auscultate.estimators.nested`); one made with other settings than ``rep`` is named, not
    used. ``error``: why the file could not be read; ``details``: the details file the card links to."""
    if error is not None:
        return (
            None,
            ["", f"`{name}` could not be read ({error}); rerun `python -m auscultate.estimators.nested`."],
            [],
        )
    if nest is None:
        return None, [], []
    diff = matches(nest, rep)
    clock_note = _clock_only_difference(nest, rep) if diff == ["budget"] else None
    if diff and clock_note is None:
        return (
            None,
            [
                "",
                f"`{name}` was made with other settings than this model (they differ in: {', '.join(diff)});"
                " its figures are not shown. Rerun it with this model's settings:"
                f" `{_nested_command(rep)}`.",
            ],
            [],
        )
    folds = nest.get("folds") or []
    pool = nest.get("pooled") or {}
    lines = [
        "",
        f"### Nested patient-grouped {nest.get('outer_folds')}-fold CV of the whole training procedure",
        "",
        *([clock_note, ""] if clock_note else []),
        "Each outer fold reruns the whole procedure (TPOT's search, the choice among its families, the"
        " fit) on its training patients only, so every recording is scored by a model whose making never"
        f" saw its patient; per-fold figures and the selection's candidates: [{details}]({details}).",
    ]
    table = [
        "",
        "Outer fold assignment seed "
        + str(nest.get("fold_seed"))
        + f" (the report's grouped CV starts at seed {int(rep.get('seed') or 0) + 1}; with the same seed the"
        " folds are the same):",
        "",
        "| metric | pooled out-of-fold | mean of folds | per fold |",
        "| --- | --- | --- | --- |",
    ]
    for key in REPEATED_KEYS:
        if pool.get(key) is None:
            continue
        per = ", ".join(_fmt(f.get(key)) for f in folds)
        table.append(f"| {key} | {_fmt(pool.get(key))} | {_fmt(nest.get(f'{key}_mean'))} | {per} |")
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
    more = [
        "",
        f"## Nested CV of the whole training procedure (`{name}`)",
        "",
        f"Command: `{nest.get('command')}`",
        *table,
    ]
    cands = [a.get("candidates_pooled") or [] for a in nest.get("assignments") or []]
    if cands and all(cands):
        # without real labels (lung) there is no AUC to show: the MAE alone
        shown: tuple[str, ...] = ("auc_real", "auc_crop4", "mae_degraded")
        if all(c.get("auc_real") is None for x in cands for c in x):
            shown = ("mae_degraded",)
        more += [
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
            more.append(f"| {cands[0][c].get('candidate')} | " + " | ".join(cells) + " |")
    more += [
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
        more += [
            "",
            "Reliability on real labels (nested, pooled out-of-fold):",
            "",
            "| score bin | n | mean score | share labelled good |",
            "| --- | --- | --- | --- |",
        ]
        for r in nest["pooled_reliability"]:
            more.append(
                f"| {r['lo']:.1f}-{r['hi']:.1f} | {r['n']} | {_fmt(r['mean_score'])} | {_fmt(r['frac_good'])} |"
            )
    return nest, lines, more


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


METRIC_KEYS = (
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
)
"""The held-out metrics tabulated against the two baselines."""

INTENDED_USE = {
    "heart": (
        "Scores how usable a heart-sound recording is, as the robotic exam needs it: the quality is the"
        " feedback its Bayesian optimisation uses to choose where to place the stethoscope next and when"
        " a location is good enough. It judges the recording, not the heart: it detects no murmur or"
        " disease and must not be used to. It was trained and checked on public recordings made by hand"
        " with clinical stethoscopes (PASCAL, CirCor; ICBHI lung sounds as noise) and on the simulator,"
        " never on recordings from the robot's own stethoscope."
    ),
    "lung": (
        "Scores how usable a lung-sound recording is, as the robotic exam needs it: the quality is the"
        " feedback its Bayesian optimisation uses to choose where to place the stethoscope next and when"
        " a location is good enough. It judges the recording, not the lungs: crackles and wheezes count"
        " as lung sound, and it detects no disease. No real lung quality labels exist here: it learnt"
        " from graded degradations of 10 ICBHI recordings (5 patients) and the simulator, and was never"
        " checked on recordings from the robot's own stethoscope."
    ),
}
"""What each model is for, and what it must not be used for."""

SEEN_WHEN_FIXED = {"heart": (1, 2, 3)}
"""Fold assignment seeds of the nested CV whose held-out figures were seen when the heart model's
``--selection average`` rule was fixed (the later ones were not)."""


def _clean_note(s: str, nested: dict[str, Any] | None) -> str:
    """Which figures are not independent evidence, because a choice of the procedure saw them."""
    if s == "lung":
        return (
            "**Not independent evidence.** The training-only augmentation (`--n-augment`, recoloured"
            f" copies up to +-{_db_per_octave(AUGMENT_TILT)} dB/octave) was tuned leave-one-patient-out on"
            " the same 5 patients whose figures meet the 0.0733 target here, so those figures are"
            " optimistic; only recordings of other patients and devices can confirm it."
        )
    seen = SEEN_WHEN_FIXED.get(s, ())
    runs = (nested or {}).get("assignments") or []
    auc = {a.get("fold_seed"): (a.get("pooled") or {}).get("auc_real") for a in runs}
    ivs: dict[Any, dict[str, Any]] = {}
    for a in runs:
        ci = (a.get("pooled_intervals") or {}).get("auc_real")
        if isinstance(ci, dict):
            ivs[a.get("fold_seed")] = ci

    def figs(seeds: list[Any]) -> str:
        return ", ".join(_fmt(auc[k]) for k in seeds if auc.get(k) is not None)

    before, after = [k for k in auc if k in seen], [k for k in auc if k not in seen]
    iv = [f"seed {k}: [{ivs[k]['lo']:.3f}, {ivs[k]['hi']:.3f}]" for k in after if k in ivs]
    text = (
        "**Not independent evidence.** The selection rule (`--selection average`, the mean of TPOT's best"
        " families) was chosen after seeing the nested CV's held-out figures of fold assignments "
        + ", ".join(str(k) for k in seen)
        + (f" (pooled AUC {figs(before)})" if before else "")
        + ", so those are not independent evidence for it"
    )
    if after:
        text += f"; assignments {', '.join(str(k) for k in after)} ({figs(after)}) had not been seen when it was fixed"
        text += f" (95 % patient-bootstrap interval {'; '.join(iv)})" if iv else ""
    return text + "."


def _table(rows: list[dict[str, Any]], cols: tuple[str, ...]) -> list[str]:
    """A reliability table (``lo``, ``hi``, ``n``, ``mean_score``, ``frac_good`` rows)."""
    out = ["| " + " | ".join(cols) + " |", "|" + " --- |" * len(cols)]
    for r in rows:
        out.append(
            f"| {r['lo']:.1f}-{r['hi']:.1f} | {r['n']} | {_fmt(r['mean_score'])} | {_fmt(r['frac_good'])} |"
        )
    return out


RELIABILITY_COLS = ("score bin", "n", "mean score", "share labelled good")


def _data_lines(rep: dict[str, Any]) -> list[str]:
    """The training data, its labels, the split and the data hashes."""
    s = rep["structure"]
    if s == "heart":
        lines = [
            "* **Real labels**: PASCAL set_b clean (`normal`, `murmur`) -> 0.8, noisy (`noisynormal`,",
            "  `noisymurmur`) -> 0.25; set_a `artifact` -> 0.25, `normal` -> 0.8. Full recordings and centre 4 s crops.",
            "* **Graded degradations** (continuous labels `0.8 * (1 - level)`): PASCAL-clean set_b and CirCor",
            "  recordings with a decided murmur label and segmented fraction >= 0.6, degraded by real noise",
            "  (ICBHI lung sounds = breath over heart; PASCAL set_a artifact recordings), pink ambient noise, rub,",
            "  motor hum, clipping, muffling, dropout (`estimators/degrade.py`).",
            "* **Weak labels (evaluation only)**: CirCor `Murmur = Unknown` and `segmented_fraction`.",
        ]
    else:
        lines = [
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
    return lines + [f"* `{k}`: `{v}`" for k, v in rep["data_hashes"].items()]


def _targets_lines(rep: dict[str, Any], nested: dict[str, Any] | None) -> list[str]:
    """The targets table: each target on the split, the grouped CV and the nested CV, with intervals."""
    s = rep["structure"]
    m = rep["model"]
    cv_ = rep.get("group_cv") or {}
    pool = cv_.get("pooled") or {}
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
    lines = [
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
    return lines


CARD_METRIC_KEYS = ("auc_real", "auc_crop4", "mae_degraded", "spearman_sim_sweep", "n_real", "n_degraded")
"""The held-out metrics the card compares with the baselines (the targets' and the counts)."""


def _baseline_lines(rep: dict[str, Any], keys: tuple[str, ...]) -> list[str]:
    """The model's held-out figures beside the linear and constant baselines' (metrics with a value)."""
    m, lin, con = rep["model"], rep["baseline_linear"], rep["baseline_constant"]
    lines = ["| metric | model | linear (StandardScaler+RidgeCV) | constant |", "| --- | --- | --- | --- |"]
    for k in keys:
        if m.get(k) is not None or lin.get(k) is not None:
            lines.append(f"| {k} | {_fmt(m.get(k))} | {_fmt(lin.get(k))} | {_fmt(con.get(k))} |")
    return lines


def render_card(
    rep: dict[str, Any],
    nested: dict[str, Any] | None = None,
    *,
    nested_name: str | None = None,
    nested_error: str | None = None,
    details: str | None = None,
    studies: str | None = None,
) -> str:
    """The model card (Markdown) of a training report (:func:`auscultate.estimators.train.train`): intended
    use, data, metrics with intervals, limitations, how to retrain, licenses. No I/O.

    ``nested``: the nested CV report (:mod:`auscultate.estimators.nested`, file ``nested_name``), shown
    beside the report's figures when made with the same settings; ``nested_error``: why its file could
    not be read. The card links to ``details`` (:func:`render_details`, default
    ``DETAILS_<structure>.md``) and to ``studies``, the experiment diary (``STUDIES_<structure>.md``)."""
    s = rep["structure"]
    nested_name = nested_name or f"nested_{s}.json"
    details = details or f"DETAILS_{s}.md"
    studies = studies or f"STUDIES_{s}.md"
    nest, nested_lines, _ = _nested_section(nested, rep, nested_name, nested_error, details)
    win = rep.get("windows")
    sel = rep.get("selection") or {}
    chosen = sel.get("chosen")
    lines = [
        f"# Model card: {s} sound-quality estimator",
        "",
        f"Every figure is from `report_{s}.json`" + (f" and `{nested_name}`" if nest else "") + ";"
        f" the tables behind them (per fold, reliability, feature importance, model selection) are in"
        f" [{details}]({details}), and what was tried on the way, with its figures, in [{studies}]({studies}).",
        "",
        "## Intended use",
        "",
        INTENDED_USE.get(s, ""),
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
        "## Training data and labels",
        "",
        *_data_lines(rep),
        "",
        "## Metrics",
        "",
        "### Targets (issue 4) and where this model stands",
        "",
        *_targets_lines(rep, nest),
        *nested_lines,
        "",
        "### Held-out split against two baselines fitted on the same rows (all metrics: details)",
        "",
        *_baseline_lines(rep, CARD_METRIC_KEYS),
    ]
    lines += [
        "",
        "## Limitations",
        "",
        _limits(s, rep, nest),
        "",
        _clean_note(s, nest),
        "",
        "## How to retrain",
        "",
        f"Command: `{rep['command']}`",
        "",
        f"Budget: {rep['budget']}, seed {rep['seed']}. The paper used generations 100, population 100"
        " (`--paper-budget`)." + _search_sentence(sel),
        "",
        "Model: "
        + (
            f"{sel.get('rule')}: **{' + '.join(chosen)}**"
            if isinstance(chosen, list)
            else str(sel.get("rule", "TPOT's pick"))
        )
        + f" (the pipeline and the selection table: [{details}]({details})).",
        "",
        f"The nested CV of the whole procedure with the same options: `{_nested_command(rep)}`"
        " (`--assignments N` for more fold assignments). Re-render this card and its details from the"
        f" reports, without retraining: `python -m auscultate.estimators.card estimators/models/report_{s}.json"
        f" estimators/models/MODEL_CARD_{s}.md`.",
        "",
        "Package versions: " + ", ".join(f"{k} {v}" for k, v in rep["versions"].items()) + ".",
        "",
        "## Data licenses and attribution",
        "",
        LICENSES,
    ]
    return "\n".join(lines) + "\n"


def render_details(
    rep: dict[str, Any],
    nested: dict[str, Any] | None = None,
    *,
    nested_name: str | None = None,
    card: str | None = None,
) -> str:
    """The figure tables behind the model card (Markdown): the model and its selection, features,
    per-fold CV, reliability, MAE by degradation kind, permutation importance and the nested CV's
    candidates. No I/O; ``card``: the card's file name it links back to."""
    s = rep["structure"]
    nested_name = nested_name or f"nested_{s}.json"
    card = card or f"MODEL_CARD_{s}.md"
    m = rep["model"]
    nest, _, nested_details = _nested_section(nested, rep, nested_name, details=card)
    cvr = rep.get("group_cv") or {}
    pool = cvr.get("pooled") or {}
    lines = [
        f"# Figures behind the {s} model card",
        "",
        f"Rendered with [{card}]({card}) from `report_{s}.json`"
        + (f" and `{nested_name}`" if nest else "")
        + ".",
        "",
        "## Held-out metrics (patients not trained on)",
        "",
        *_baseline_lines(rep, METRIC_KEYS),
        "",
        "## The model",
        "",
        f"Model (chosen from TPOT's search, see *Model selection*): `{rep['pipeline']}`",
        "",
        *_selection_lines(rep.get("selection") or {}, int(rep.get("n_augment") or 0)),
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
    ]
    if cvr.get("folds"):
        lines += [
            "",
            f"## Patient-grouped {cvr['k']}-fold cross-validation of the same pipeline (refit per fold)",
            "",
            "| metric | mean | std | per fold |",
            "| --- | --- | --- | --- |",
        ]
        for key in CV_KEYS:
            if cvr.get(f"{key}_mean") is None:
                continue
            per = ", ".join(_fmt(f.get(key)) for f in cvr["folds"])
            lines.append(f"| {key} | {_fmt(cvr[f'{key}_mean'])} | {_fmt(cvr[f'{key}_std'])} | {per} |")
    lines += ["", "## Held-out split and pooled CV: reliability, degradation kinds, feature importance"]
    if m.get("mae_degraded_by_kind"):
        lines += [
            "",
            "MAE on degradations by kind (model): "
            + ", ".join(f"{k} {v:.3f}" for k, v in m["mae_degraded_by_kind"].items()),
        ]
    if pool.get("mae_degraded_by_kind"):
        lines += [
            "",
            "MAE on degradations by kind (pooled out-of-fold, grouped CV): "
            + ", ".join(f"{k} {v:.3f}" for k, v in pool["mae_degraded_by_kind"].items()),
        ]
    if m.get("reliability"):
        lines += [
            "",
            "### Reliability on real labels (held-out)",
            "",
            *_table(m["reliability"], RELIABILITY_COLS),
        ]
    if cvr.get("pooled_reliability"):
        lines += [
            "",
            "### Reliability on real labels (pooled out-of-fold, grouped CV: every recording scored by a"
            " model that did not train on its patient)",
            "",
            *_table(cvr["pooled_reliability"], RELIABILITY_COLS),
        ]
    lines += [
        "",
        "### Permutation importance (held-out rows, increase in MAE when a feature is shuffled)",
        "",
        "| feature | mean | std |",
        "| --- | --- | --- |",
    ]
    for name, mean, std in rep["importance"]:
        lines.append(f"| {name} | {mean:.4f} | {std:.4f} |")
    lines += nested_details
    return "\n".join(lines) + "\n"


def write_model_card(path: Path, rep: dict[str, Any]) -> None:
    """Write the card of a training report (:func:`render_card`) and ``DETAILS_<structure>.md`` beside
    it (:func:`render_details`), with the ``nested_<structure>.json`` beside it when there is one."""
    import json

    path = Path(path)
    s = rep["structure"]
    file = path.parent / f"nested_{s}.json"
    nested, error = None, None
    if file.is_file():
        try:
            nested = json.loads(file.read_text())
        except (OSError, ValueError) as exc:
            error = str(exc)
    details = f"DETAILS_{s}.md"
    path.write_text(render_card(rep, nested, nested_name=file.name, nested_error=error, details=details))
    (path.parent / details).write_text(render_details(rep, nested, nested_name=file.name, card=path.name))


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
