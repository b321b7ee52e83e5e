"""Model card writer: features, versions, data and hashes, metrics with baselines, command, licenses."""

from __future__ import annotations

from pathlib import Path
from typing import Any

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


LIMITS = {
    "heart": (
        "**Limitations.** The real good/poor labels are binary (PASCAL), so their mapping to 0.8/0.25 is"
        " a convention; the held-out split has only 44 real recordings (28 PASCAL patient groups), so its AUC moves"
        " by about +-0.06 between splits (see the grouped CV). The real-label AUC is below the 0.90 target: a"
        " logistic model trained on the real labels alone reaches about 0.90 in grouped CV on these"
        " features, and mixing in the degradations costs ~0.03-0.05 AUC while making the score continuous."
        " PhysioNet 2016 is not used (no quality labels in the bundle)."
    ),
    "lung": (
        "**Limitations.** No real lung quality labels exist here: the score is learnt from degradations of"
        " 10 ICBHI recordings of 5 patients (4 devices) and from the simulator, and is checked only on"
        " them. With 5 patients the held-out split is a single patient (MAE 0.08-0.20 depending on"
        " which, see the leave-one-patient-out CV); the 0.0733 target is not met in CV."
        " Crackles and wheezes are treated as part of the lung sound, not as noise."
    ),
}


def _fmt(v: Any) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return f"{v:.4f}"
    return str(v)


def write_model_card(path: Path, rep: dict[str, Any]) -> None:
    """Write the markdown card for a training report from :func:`estimators.train.train`."""
    s = rep["structure"]
    m, lin, con = rep["model"], rep["baseline_linear"], rep["baseline_constant"]
    keys = [
        "auc_real",
        "auc_crop4",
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
    lines = [
        f"# Model card: {s} sound-quality estimator",
        "",
        f"File: `estimators/models/{s}.joblib` (joblib dict; `pipeline` is a fitted scikit-learn Pipeline,",
        "loads without TPOT). Output: quality in [0, 1] (clipped); flags `silent`, `clipped`, `too_short` give 0.",
        "",
        "## How it was made",
        "",
        f"Command: `{rep['command']}`",
        "",
        f"Pipeline found by TPOT: `{rep['pipeline']}`",
        "",
        f"Budget: {rep['budget']}, seed {rep['seed']}. The paper used generations 100, population 100",
        "(`--paper-budget`).",
        "",
        "Pre-processing: resample to 4 kHz, spectral-gating noise reduction (noisereduce, stationary,",
        f"n_fft 256), zero-phase Butterworth band-pass ({'50-250' if s == 'heart' else '200-1000'} Hz).",
        "",
        "Features (formulas and sources in `estimators/features.py`): "
        + ", ".join(f"`{n}`" for n in FEATURE_NAMES),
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
            "  clipping, muffling, dropout.",
        ]
    lines += [
        "* **Simulator** recordings (`adapters.sim.sound.synthesize`): label `quality * force_factor(force)`,",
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
        for key in (
            "auc_real",
            "auc_crop4",
            "mae_degraded",
            "auc_weak_circor",
            "spearman_sim_mixed",
            "mae_sim",
        ):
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
    lines += ["", "## Targets (issue 4) and where this model stands", ""]
    cv_ = rep.get("group_cv") or {}
    targets = (
        [
            ("AUC good/poor, full recordings", ">= 0.90", m.get("auc_real"), cv_.get("auc_real_mean")),
            ("AUC good/poor, 4 s crops", ">= 0.82", m.get("auc_crop4"), cv_.get("auc_crop4_mean")),
            ("MAE graded degradations", "<= 0.0945", m.get("mae_degraded"), cv_.get("mae_degraded_mean")),
            ("Spearman on simulator sweep", ">= 0.8", m.get("spearman_sim_sweep"), None),
        ]
        if s == "heart"
        else [
            ("MAE graded degradations", "<= 0.0733", m.get("mae_degraded"), cv_.get("mae_degraded_mean")),
            ("Spearman on simulator sweep", ">= 0.8", m.get("spearman_sim_sweep"), None),
        ]
    )
    lines += ["| target | required | held-out split | grouped CV mean |", "| --- | --- | --- | --- |"]
    lines += [f"| {a} | {b} | {_fmt(c)} | {_fmt(d)} |" for a, b, c, d in targets]
    lines += ["", LIMITS[s]]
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
        print("usage: python -m estimators.card REPORT.json CARD.md", file=sys.stderr)
        return 2
    write_model_card(Path(args[1]), json.loads(Path(args[0]).read_text()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
