"""Scores the library's monitors on captured held-out rows (``capture_path_features.py``), in seconds.

Not a test. Each captured unit holds the out-of-fold training rows of every column and the
fold-mean features of every prefix of its test executions, so any feature set's monitor can be
rebuilt from them exactly as ``cj.fit_monitor`` builds it (``monitor.one_model.fit_monitor_from_features``:
the "2d" rule, its Platt scaling on nested decisions, ``monitor.alarm.fit_alarm_levels``) and
scored on the test executions. Prints, per model kind: macro-F1 per family and pooled with 95 %
t intervals over units, ROC AUC, the pooled expected calibration error (every unit's test
probabilities in one reliability diagram, 10 bins), paired differences against the first set,
and the alarms (successes ever alarmed; near-misses alarmed before their last keyframe, by it,
or flagged there by the verdict; the detours' median delay from their first keyframe off the path).

    PYTHONPATH=. .venv/bin/python benchmarks/probes/path_rules.py /tmp/capture_tune/units.pkl --sets goal_dims path contrast
"""

from __future__ import annotations

import argparse
import pickle

import numpy as np

from cflow_jax import metrics
from cflow_jax.experiments.monitoring_report import interval
from cflow_jax.monitor.alarm import ALARM_MARGIN, fit_alarm_levels
from cflow_jax.monitor.features import feature_names
from cflow_jax.monitor.one_model import fit_monitor_from_features

FAMILIES = ("truncation", "end_offset", "detour", "time_warp")


def ece(p: np.ndarray, y: np.ndarray, bins: int = 10) -> float:
    """Expected calibration error: sum over equal-width bins of |mean p - share of successes| x the bin's share."""
    idx = np.minimum((p * bins).astype(int), bins - 1)
    return float(sum(abs(p[idx == b].mean() - y[idx == b].mean()) * np.mean(idx == b) for b in range(bins) if np.any(idx == b)))


def score_unit(u: dict, feature_set: str, margin: float = ALARM_MARGIN) -> dict:
    """The set's monitor rebuilt on the unit's rows and scored on its test executions."""
    dim = sum(n.startswith("goal_log_likelihood_") for n in u["names"])
    names = feature_names(feature_set, dim)
    cols = [u["names"].index(n) for n in names]
    f, y, folds = u["train_features"][:, cols], u["train_labels"], u["train_folds"]
    mon = fit_monitor_from_features(f[y], f[~y], feature_set=feature_set, folds=np.r_[folds[y], folds[~y]])
    prefix = u["test_prefix"][..., cols]
    lengths, yt = u["test_lengths"], u["test_labels"]
    whole = prefix[np.arange(len(lengths)), lengths - 1]
    p = np.asarray(mon.probability(mon.decide(whole)), np.float64)
    out = {"f1": metrics.macro_f1(yt, p >= 0.5), "auc": metrics.roc_auc(yt, p), "p": p, "y": yt}
    alarm_cols, levels = fit_alarm_levels(f[y], names, margin)
    if alarm_cols:
        idx = [names.index(c) for c in alarm_cols]
        fired = np.any(np.nan_to_num(prefix[..., idx], nan=np.inf) < levels, axis=-1)
        first = np.where(fired.any(1), fired.argmax(1), -1)
        n = ~yt
        out.update(alarm_success=float(np.mean(first[yt] >= 0)),
                   alarm_early=float(np.mean((first[n] >= 0) & (first[n] < lengths[n] - 1))),
                   alarm_by_end=float(np.mean(first[n] >= 0)),
                   flagged_by_end=float(np.mean((first[n] >= 0) | (p[n] < 0.5))))
        if u["family"] == "detour":
            out["delays"] = [int(a - o) for a, o in zip(first[n], u["onsets"]) if a >= 0 and o >= 0]
    return out


def _cell(values) -> str:
    if not values:
        return "-"
    iv = interval(values)
    return f"{iv['mean']:.3f}" + ("" if iv["ci95"] is None else f" ± {iv['ci95']:.3f}")


def report(units, sets, margin: float = ALARM_MARGIN) -> str:
    lines = []
    for kind in sorted({u["model"] for u in units}):
        mine = [u for u in units if u["model"] == kind]
        scores = {s: [score_unit(u, s, margin) for u in mine] for s in sets}
        lines.append(f"\n### {kind} ({len(mine)} units)\n")
        lines.append("| set | " + " | ".join(FAMILIES) + " | pooled macro-F1 | ROC AUC | pooled ECE |\n|---|" + "---|" * (len(FAMILIES) + 3))
        for s in sets:
            by_family = [_cell([r["f1"] for r, u in zip(scores[s], mine) if u["family"] == fam]) for fam in FAMILIES]
            pooled_p = np.concatenate([r["p"] for r in scores[s]])
            pooled_y = np.concatenate([r["y"] for r in scores[s]])
            lines.append(f"| {s} | " + " | ".join(by_family) + f" | {_cell([r['f1'] for r in scores[s]])} | "
                         f"{_cell([r['auc'] for r in scores[s]])} | {ece(pooled_p, pooled_y):.3f} |")
        if all("knn_decisions" in u for u in mine):  # the baseline on the same splits (no probability)
            knn = [{"f1": metrics.macro_f1(u["test_labels"], u["knn_decisions"] >= 0),
                    "auc": metrics.roc_auc(u["test_labels"], u["knn_decisions"])} for u in mine]
            by_family = [_cell([r["f1"] for r, u in zip(knn, mine) if u["family"] == fam]) for fam in FAMILIES]
            lines.append("| knn-dtw | " + " | ".join(by_family) + f" | {_cell([r['f1'] for r in knn])} | {_cell([r['auc'] for r in knn])} | - |")
            scores["knn-dtw"] = knn
        base = sets[0]
        lines.append(f"\nPaired macro-F1, set - {base} (per unit, 95 % t interval):\n")
        for s in list(sets[1:]) + (["knn-dtw"] if "knn-dtw" in scores else []):
            cells = []
            for fam in FAMILIES + ("pooled",):
                d = [a["f1"] - b["f1"] for a, b, u in zip(scores[s], scores[base], mine) if fam == "pooled" or u["family"] == fam]
                cells.append(f"{fam} {_cell(d)}")
            lines.append(f"- {s}: " + "; ".join(cells))
        lines.append("\nAlarms (margin %.1f spreads below the worst out-of-fold success):\n" % margin)
        lines.append("| set | successes ever alarmed | " + " | ".join(f"{f}: early / by end / flagged" for f in FAMILIES) + " | detour delay (median) |")
        lines.append("|---|---|" + "---|" * (len(FAMILIES) + 1))
        for s in sets:
            rs = scores[s]
            if "alarm_success" not in rs[0]:
                continue
            fam_cells = []
            for fam in FAMILIES:
                sel = [r for r, u in zip(rs, mine) if u["family"] == fam]
                fam_cells.append(" / ".join(f"{np.mean([r[k] for r in sel]):.2f}" for k in ("alarm_early", "alarm_by_end", "flagged_by_end")) if sel else "-")
            delays = [d for r in rs for d in r.get("delays", [])]
            lines.append(f"| {s} | {np.mean([r['alarm_success'] for r in rs]):.3f} | " + " | ".join(fam_cells)
                         + f" | {np.median(delays) if delays else '-'} |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("units", nargs="+", help="units.pkl files of capture_path_features.py")
    ap.add_argument("--sets", nargs="+", default=["goal_dims", "path", "contrast"])
    ap.add_argument("--margin", type=float, default=ALARM_MARGIN)
    args = ap.parse_args(argv)
    units = [u for path in args.units for u in pickle.loads(open(path, "rb").read())]
    print(report(units, args.sets, args.margin))


if __name__ == "__main__":
    main()
