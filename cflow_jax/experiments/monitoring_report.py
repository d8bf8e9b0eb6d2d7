"""Summary, tables and plots of the monitoring experiment.

Every metric is summarised over the experiment's units (shapes x repeats) by its mean, the
sample standard deviation (ddof = 1) and the half-width of a 95 % Student t interval,
t_{0.975, n-1} * std / sqrt(n) (None for n < 2). Rows: each K, "ensemble" and "select"
(the K-free monitors) and "mean_over_K" (each unit's mean over the K, then summarised, so
its interval is over units too).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

import numpy as np

from cflow_jax.data.lasa import LASA_NUM_DEMOS
from cflow_jax.data.split import num_train_demos
from cflow_jax.experiments.monitor_eval import (
    DEFAULT_VARIANT,
    FEATURES,
    K_FREE,
    KERNEL_VARIANT,
    KNN_VARIANT,
    MODEL_FREE_VARIANTS,
    NEGATIVES,
    ROW_VARIANTS,
    VARIANTS,
)
from cflow_jax.experiments.store import markdown_table, write_json

MEAN_OVER_K = "mean_over_K"
INTERVAL = "95 % Student t interval over units (shapes x repeats): mean ± t_{0.975,n-1} std / sqrt(n), std with ddof=1"


def interval(values) -> dict:
    """{"mean", "std", "ci95", "n"} of a 1-D sample (std ddof=1; ci95 the t half-width, None for n < 2)."""
    from scipy import stats

    v = np.asarray(values, np.float64)
    n = int(v.size)
    if n < 2:
        return {"mean": float(v.mean()), "std": None, "ci95": None, "n": n}
    std = float(v.std(ddof=1))
    return {"mean": float(v.mean()), "std": std, "ci95": float(stats.t.ppf(0.975, n - 1) * std / np.sqrt(n)), "n": n}


def shape_name(shape) -> str:
    """A shape's name, or "A+B" for shapes pooled as one skill."""
    return shape if isinstance(shape, str) else "+".join(shape)


def _is_metric(name: str, value) -> bool:
    if name == "trace_per_kf" or isinstance(value, (bool, list, dict)) or value is None:
        return False
    return "/" in name or name.endswith("_ll_per_kf") or name == "iterations"


def evidence_counts(records: Sequence[dict], protocol) -> dict:
    """{model: {family: {feature set: count}}}: what the default monitor decided on, over units x K."""
    out: dict = {}
    for r in records:
        for family, chosen in (r.get("default_evidence") or {}).items():
            counts = out.setdefault(r["key"]["model"], {}).setdefault(family, {})
            counts[chosen] = counts.get(chosen, 0) + 1
    return out


def evidence_table(summary: dict) -> str:
    """Markdown: per model and family, the sets the default monitor chose and how often (units x K)."""
    counts = summary.get("default_evidence") or {}
    families = summary["families"]
    rows = [[kind] + [", ".join(f"{name} {n}" for name, n in sorted(per.get(f, {}).items(), key=lambda kv: -kv[1])) or "-" for f in families]
            for kind, per in counts.items()]
    return markdown_table(["model", *families], rows) if rows else "not run"


def summarize(records: Sequence[dict], protocol) -> dict:
    """{"models": {kind: {row: {metric: interval(...)} | counts}}} over shapes and repeats."""
    shapes = {shape_name(s) for s in protocol.shapes}
    ks = [int(k) for k in protocol.num_states]
    rows = [str(k) for k in ks] + list(K_FREE)
    out = {"families": list(protocol.near_miss_families), "variants": list(ROW_VARIANTS), "rows": rows + [MEAN_OVER_K], "interval": INTERVAL, "models": {},
           "default_monitor": sorted({r["default_monitor"] for r in records if r.get("default_monitor")}),
           "default_evidence": evidence_counts(records, protocol)}
    for kind in protocol.models:
        mine = [r for r in records if r["key"]["model"] == kind and r["key"]["shape"] in shapes]
        per_row = {}
        for row in rows:
            sel = [r for r in mine if str(r["key"]["K"]) == row]
            if not sel:
                continue
            entry = {"n": len(sel), "failed": int(sum(bool(r.get("failed")) for r in sel))}
            names = sorted({m for r in sel for m, v in r.items() if m != "key" and _is_metric(m, v)})
            for m in names:
                vals = [r[m] for r in sel if r.get(m) is not None]
                if vals:
                    entry[m] = interval(vals)
            conv = [r["converged"] for r in sel if "converged" in r]
            if conv:
                entry["stopped_on_criterion"] = int(sum(conv))
                entry["stopped_on_cap"] = int(len(conv) - sum(conv))
            per_row[row] = entry
        units: dict = {}
        for r in mine:
            if isinstance(r["key"]["K"], int) and r["key"]["K"] in ks:
                units.setdefault((r["key"]["shape"], r["key"]["repeat"]), []).append(r)
        if units:
            names = sorted({m for recs in units.values() for r in recs for m, v in r.items() if "/" in m and _is_metric(m, v)})
            entry = {"n": len(units)}
            for m in names:
                means = [np.mean([r[m] for r in recs if r.get(m) is not None]) for recs in units.values() if any(r.get(m) is not None for r in recs)]
                if means:
                    entry[m] = interval(means)
            per_row[MEAN_OVER_K] = entry
        out["models"][kind] = per_row
    return out


def _cell(entry: dict | None, metric: str) -> str:
    v = (entry or {}).get(metric)
    if not v:
        return "–"
    return f"{v['mean']:.2f}" if v.get("ci95") is None else f"{v['mean']:.2f} ± {v['ci95']:.2f}"


def _variants_present(summary: dict, prefix: str, per: dict | None = None) -> list[str]:
    """The monitors with an F1 under ``prefix``: in any model's rows, or in ``per`` (one model's) alone."""
    pers = summary["models"].values() if per is None else [per]
    return [v for v in ROW_VARIANTS if any(f"{prefix}/{v}/f1" in e for p in pers for e in p.values())]


def family_table(summary: dict, family: str, score: str = "f1", negatives: str = "nm", features: str = "2d") -> str:
    """Rows (model, monitor variant); columns each K, the K-free rows and the mean over K."""
    rows_k = [r for r in summary["rows"] if r not in (*K_FREE, MEAN_OVER_K)]
    prefix = f"{family}/{negatives}/{features}"
    header = ["model", "monitor"] + [f"K={k}" for k in rows_k] + ["K-free ensemble", "K-select", "mean over K"]
    rows = []
    for kind, per in summary["models"].items():
        for variant in _variants_present(summary, prefix, per):
            metric = f"{prefix}/{variant}/{score}"
            rows.append([kind, variant] + [_cell(per.get(r), metric) for r in (*rows_k, *K_FREE, MEAN_OVER_K)])
    return markdown_table(header, rows)


def threshold_table(summary: dict, family: str, negatives: str = "nm", features: str = "2d") -> str:
    """Fitted-threshold F1, best-threshold (oracle) F1 and their gap, over K and for the ensemble."""
    prefix = f"{family}/{negatives}/{features}"
    header = ["model", "monitor", "fitted F1 (mean over K)", "best-threshold F1", "gap", "ensemble fitted", "ensemble best", "ensemble gap"]
    rows = []
    for kind, per in summary["models"].items():
        for variant in _variants_present(summary, prefix, per):
            row = [kind, variant]
            for r in (MEAN_OVER_K, "ensemble"):
                f1 = per.get(r, {}).get(f"{prefix}/{variant}/f1", {}).get("mean", float("nan"))
                best = per.get(r, {}).get(f"{prefix}/{variant}/best_f1", {}).get("mean", float("nan"))
                row += [f"{f1:.2f}", f"{best:.2f}", f"{best - f1:.2f}"]
            rows.append(row)
    return markdown_table(header, rows)


def overview_table(summary: dict, score: str = "f1", row: str = MEAN_OVER_K) -> str:
    """Rows (model, variant); columns every family (2-D monitor, near-miss negatives)."""
    families = summary["families"]
    header = ["model", "monitor"] + families
    rows = []
    for kind, per in summary["models"].items():
        for variant in ROW_VARIANTS:
            cells = [_cell(per.get(row), f"{f}/nm/2d/{variant}/{score}") for f in families]
            if any(c != "–" for c in cells):
                rows.append([kind, variant] + cells)
    return markdown_table(header, rows)


def other_monitors_table(summary: dict) -> str:
    """Mean macro-F1 over K and families of every (negatives, features, variant)."""
    families = summary["families"]
    combos = [(n, f, v) for n in NEGATIVES for f in FEATURES for v in ROW_VARIANTS]
    combos = [c for c in combos if any(f"{fam}/{c[0]}/{c[1]}/{c[2]}/f1" in e for fam in families for per in summary["models"].values() for e in per.values())]
    rows = []
    for kind, per in summary["models"].items():
        entry = per.get(MEAN_OVER_K, {})
        row = [kind]
        for n, f, v in combos:
            vals = [entry[f"{fam}/{n}/{f}/{v}/f1"]["mean"] for fam in families if f"{fam}/{n}/{f}/{v}/f1" in entry]
            row.append(float(np.mean(vals)) if vals else "–")
        fails = sum(e.get("failed", 0) for r, e in per.items() if r not in (*K_FREE, MEAN_OVER_K))
        n = sum(e.get("n", 0) for r, e in per.items() if r not in (*K_FREE, MEAN_OVER_K))
        rows.append(row + [f"{fails}/{n}"])
    return markdown_table(["model"] + [f"{n} {f} {v}" for n, f, v in combos] + ["failed fits"], rows)


OVERVIEW_FIGURE = "overview.png"
THESIS_VARIANT = "in-sample"


def _metric_of(per: dict, family: str, variant: str, row: str) -> str:
    """The F1 metric a model's rows hold for ``variant``: its own, or its model-free classifier's (1-NN DTW, kernel ridge)."""
    own = f"{family}/nm/2d/{variant}/f1"
    if own in per.get(row, {}):
        return own
    return next((m for v in MODEL_FREE_VARIANTS if (m := f"{family}/nm/2d/{v}/f1") in per.get(row, {})), own)


def _family_bars(summary: dict, variant: str) -> dict:
    """{model: (mean F1 per family, half-width per family)} of one monitor (mean over K), the
    1-NN DTW baseline beside every monitor."""
    bars = {}
    for kind, per in summary["models"].items():
        entry = per.get(MEAN_OVER_K, {})
        cells = [entry.get(_metric_of(per, f, variant, MEAN_OVER_K)) for f in summary["families"]]
        if any(cells):
            bars[kind] = ([c["mean"] if c else np.nan for c in cells], [(c["ci95"] or 0.0) if c else np.nan for c in cells])
    return bars


def _monitors_paragraph(summary: dict, feature_set: str) -> str:
    default = "; ".join(summary.get("default_monitor") or []) or "not run"
    return (f"Monitors: **{THESIS_VARIANT}** the thesis' (classifier fitted on the full model's features of its own training "
            f"demos, features {feature_set}); **cross-fit** / **cross-fit-folds** the same features, the classifier fitted "
            f"out of fold, tested with the full model / the fold models; **{DEFAULT_VARIANT}** the library's default monitor, "
            f"`cj.fit_monitor(model, successes, near_misses, groups=...)` with its defaults on the same models ({default}); "
            f"**{KNN_VARIANT}** the model kind knn-dtw, 1-NN with dynamic time warping on the same labelled training "
            "executions (standardised by the training successes), the baseline a user would pick instead; "
            f"**{KERNEL_VARIANT}** the model kind kernel-ridge, MiniRocket-style random-convolution-kernel features with a ridge "
            "classifier on the same executions: neither has a K, their one score stands in every K row.")


def write_outputs(summary: dict, out: Path, title: str) -> None:
    from cflow_jax import plots

    write_json(out / "results.json", summary)
    parts = [f"# {title}", ""]
    protocol = summary.get("protocol")
    feature_set = protocol["feature_set"] if protocol else "thesis"
    panels = {}
    for variant, name in ((THESIS_VARIANT, f"thesis' monitor (in-sample, {feature_set} features)"), (DEFAULT_VARIANT, "library's default monitor (cj.fit_monitor)")):
        if variant in _variants_present(summary, f"{summary['families'][0]}/nm/2d"):
            panels[f"{name}, mean over K"] = _family_bars(summary, variant)
    if panels:
        fig = plots.f1_by_family(panels, summary["families"], title=f"{title}: test macro-F1, near-miss negatives (95 % t interval)")
        plots.save(fig, out / OVERVIEW_FIGURE)
        parts += [f"![macro-F1 of every near-miss family: every model with the thesis' and the library's default monitor]({OVERVIEW_FIGURE})", ""]
    parts += [f"Test scores, mean ± half-width of the {INTERVAL}.", ""]
    if protocol:
        shapes = ", ".join(shape_name(s) for s in protocol["shapes"])
        num_train = num_train_demos(protocol["train_fraction"], LASA_NUM_DEMOS)
        parts += [f"Shapes {shapes}; {num_train} training demos per shape, {protocol['repeats']} repeats, "
                  f"features {protocol['feature_set']}. K in {{{', '.join(str(k) for k in protocol['num_states'])}}}; "
                  f"models {', '.join(protocol['models'])}.", ""]
    parts += [_monitors_paragraph(summary, feature_set), ""]
    parts += ["## macro-F1 of every family (2-D monitor, near-miss negatives, mean over K)", "", overview_table(summary), ""]
    parts += ["## ROC AUC of every family (mean over K)", "", overview_table(summary, "auc"), ""]
    parts += ["## the evidence the default monitor chose (count over units x K)", "", evidence_table(summary), ""]
    for family in summary["families"]:
        parts += [f"## {family}", "", "### macro-F1, 2-D monitor, near-miss negatives", "", family_table(summary, family), ""]
        parts += ["### ROC AUC", "", family_table(summary, family, "auc"), ""]
        parts += ["### fitted threshold against the best threshold on the test decisions", "", threshold_table(summary, family), ""]
    parts += ["## every monitor (mean macro-F1 over K and families)", "", other_monitors_table(summary), ""]
    (out / "table.md").write_text("\n".join(parts))
    ks = [r for r in summary["rows"] if r not in (*K_FREE, MEAN_OVER_K)]
    for family in summary["families"]:
        for variant in (*VARIANTS, DEFAULT_VARIANT):
            curves = {}
            for kind, per in summary["models"].items():
                metric = _metric_of(per, family, variant, ks[0])
                have = [k for k in ks if metric in per.get(k, {})]
                if have:
                    half = [per[k][metric]["ci95"] or 0.0 for k in have]
                    curves[kind] = ([int(k) for k in have], [per[k][metric]["mean"] for k in have], half)
            if variant in _variants_present(summary, f"{family}/nm/2d"):
                fig = plots.f1_against_k(curves, title=f"{title}: {family}, {variant} (95 % t interval)")
                plots.save(fig, out / f"f1_vs_k_{family}_{variant}.png")
    write_trace_plot(out, title)


def write_trace_plot(out: Path, title: str) -> None:
    """Training log-likelihood per keyframe against EM iteration for the first unit of every
    model kind at its middle K (thesis figure 5.9), from ``results.jsonl``."""
    from cflow_jax import plots

    with open(out / "results.jsonl") as f:
        records = [json.loads(line) for line in f if line.strip()]
    by_model: dict = {}
    for r in records:
        if "trace_per_kf" in r:
            by_model.setdefault(r["key"]["model"], []).append(r)
    traces = {}
    for kind, rows in by_model.items():
        first = [r for r in rows if r["key"]["shape"] == rows[0]["key"]["shape"] and r["key"]["repeat"] == rows[0]["key"]["repeat"]]
        ks = sorted(r["key"]["K"] for r in first)
        mid = ks[len(ks) // 2]
        row = next(r for r in first if r["key"]["K"] == mid)
        traces[f"{kind} (K={mid}, {row['key']['shape']}, {'criterion' if row['converged'] else 'cap'} at {row['iterations']})"] = row["trace_per_kf"]
    if traces:
        fig = plots.log_likelihood_traces(traces, title=f"{title}: EM traces (training successes)")
        plots.save(fig, out / "em_traces.png")
