"""Scores verdict rules on captured units (``capture_verdict_units.py``) in seconds.

Not a test. A rule is (evidence, threshold): the evidence is a feature set, or "auto:" a list of
candidate sets chosen per unit by nested cross-validation on the out-of-fold training rows
(``monitor.feature_choice``); the threshold is "midway" (the logistic rule's own, decision >= 0)
or "anchor" (the stricter of that and a level below the out-of-fold training successes'
decisions, ``monitor.classifier.success_anchor``). Prints per protocol and model: macro-F1 of
the verdict with 95 % t intervals over units, the best-threshold macro-F1 on the test decisions
(an oracle), ROC AUC, pooled ECE, the successes rejected and the failures caught.

    PYTHONPATH=. .venv/bin/python benchmarks/probes/verdict_rules.py /tmp/verdict_tune/units.pkl \\
        --rules contrast:midway contrast:anchor auto:default:anchor
"""

from __future__ import annotations

import argparse
import pickle
from collections import defaultdict

import numpy as np

from cflow_jax import metrics
from cflow_jax.experiments.monitoring_report import interval
from cflow_jax.monitor import anchor, classifier, feature_choice
from cflow_jax.monitor.feature_sets import feature_names
from cflow_jax.monitor.alarm import ALARM_MARGIN, fit_alarm_levels
from cflow_jax.monitor.one_model import fit_monitor_from_features

FLOOR = 0.5
DEFAULT_FLOOR = anchor.MIN_ANCHOR_SPREAD


def ece(p: np.ndarray, y: np.ndarray, bins: int = 10) -> float:
    idx = np.minimum((p * bins).astype(int), bins - 1)
    return float(sum(abs(p[idx == b].mean() - y[idx == b].mean()) * np.mean(idx == b) for b in range(bins) if np.any(idx == b)))


def _columns(u, name):
    dim = sum(n.startswith("goal_log_likelihood_") for n in u["names"])
    return [u["names"].index(n) for n in feature_names(name, dim)]


CRITERION = "f1"
TWO_SLOPES = False


def choose(u, candidates):
    f, y, folds = u["train_features"], u["train_labels"], u["train_folds"]
    dim = sum(n.startswith("goal_log_likelihood_") for n in u["names"])
    every = feature_names("every", dim)
    scores = {}
    for name in candidates:
        mask = np.zeros(f.shape[1])
        mask[[every.index(c) for c in feature_names(name, dim)]] = 1.0
        d = classifier.nested_decisions(f * mask, y, folds, classifier.DEFAULT_L2, np.float32)
        ok = np.isfinite(d)
        f1, auc = metrics.macro_f1(y[ok], d[ok] >= 0), metrics.roc_auc(y[ok], d[ok])
        a, _ = classifier.fit_platt(d[ok], y[ok])
        z = a * d[ok]
        w = np.where(y[ok], 0.5 / y[ok].sum(), 0.5 / (~y[ok]).sum())
        logloss = -float(np.sum(w * np.where(y[ok], -np.logaddexp(0, -z), -np.logaddexp(0, z))))
        scores[name] = {"f1": (f1, auc), "auc": (auc, f1), "mean": ((f1 + auc) / 2,), "logloss": (-logloss,)}[CRITERION.split("@")[0]]
    if "@" in CRITERION:  # keep the first candidate unless another beats it by more than the margin
        margin = float(CRITERION.split("@")[1])
        best = max(candidates, key=lambda n: (*scores[n], -candidates.index(n)))
        return best if scores[best][0] > scores[candidates[0]][0] + margin else candidates[0]
    return max(candidates, key=lambda n: (*scores[n], -candidates.index(n)))


def score(u, rule: str, margin: float) -> dict:
    if rule == "default":  # the library's default, exactly: "auto" (feature_choice) and the anchor at its defaults
        choice = feature_choice.choose_feature_set(u["train_features"], u["train_labels"], u["train_folds"], classifier.DEFAULT_L2,
                                                   np.float32, anchor_alpha=anchor.ANCHOR_ALPHA)
        rule = f"{choice.chosen}:lib{anchor.ANCHOR_ALPHA}_{DEFAULT_FLOOR}"
    elif rule == "previous":  # the default before: "contrast", the classifier's boundary alone
        rule = "contrast:midway"
    evidence, threshold = rule.rsplit(":", 1)
    if evidence.startswith("auto"):
        candidates = evidence.split(":", 1)[1]
        candidates = feature_choice.CANDIDATES if candidates == "default" else tuple(candidates.split("+"))
        evidence = choose(u, candidates)
    cols = _columns(u, evidence)
    f, y, folds = u["train_features"][:, cols], u["train_labels"], u["train_folds"]
    alpha = None
    if threshold.startswith("lib"):  # the library's anchor: lib{alpha}_{floor}
        alpha, floor = (float(v) for v in threshold[3:].split("_"))
        anchor.MIN_ANCHOR_SPREAD = floor
    mon = fit_monitor_from_features(f[y], f[~y], feature_set=evidence, folds=np.r_[folds[y], folds[~y]], anchor_alpha=alpha)
    lengths, yt = u["test_lengths"], u["test_labels"]
    whole = u["test_prefix"][np.arange(len(lengths)), lengths - 1][:, cols]
    d = np.asarray(mon.decide(whole), np.float64)
    ff = np.r_[f[y], f[~y]]
    yy = np.r_[np.ones(y.sum(), bool), np.zeros((~y).sum(), bool)]
    fo = np.r_[folds[y], folds[~y]]
    nested = classifier.nested_decisions(ff, yy, fo, classifier.DEFAULT_L2, np.float32, anchor_alpha=alpha)
    shift = 0.0
    if threshold == "anchor":
        ok = np.isfinite(nested) & yy
        s = nested[ok]
        if s.size >= 2:
            level = s.min() - margin * max(s.std(ddof=1), 1e-9)
            shift = max(0.0, level)
    elif threshold == "nf1" or threshold.startswith("edge"):
        ok = np.isfinite(nested)
        if yy[ok].any() and not yy[ok].all():
            shift = classifier.fit_threshold(nested[ok], yy[ok])
            if threshold.startswith("edge"):
                m = float(threshold[4:])
                s_, f_ = nested[ok & yy], nested[ok & ~yy]
                if f_.max() < s_.min():  # separable: anywhere in the gap scores alike; go to the successes' edge
                    shift = max(f_.max(), s_.min() - m * s_.std(ddof=1))
    elif threshold.startswith("q"):
        ok = np.isfinite(nested) & yy
        s = nested[ok]
        shift = max(0.0, float(np.quantile(s, float(threshold[1:])))) if s.size else 0.0
    typical = np.ones(len(d), bool)
    if threshold.startswith("box"):  # box{m}_{floor}: every column within m spreads below the worst out-of-fold success
        m, floor = (float(v) for v in threshold[3:].split("_"))
        succ = f[y]
        level = succ.min(0) - m * np.maximum(succ.std(0, ddof=1), floor)
        typical = np.all(whole >= level, axis=1)
    if threshold.startswith("tbox"):  # tbox{alpha}: t prediction bound of the demos' worst successes, per column
        from scipy import stats
        alpha = float(threshold[4:])
        succ, groups = f[y], folds[y]
        worst = np.stack([succ[groups == g].min(0) for g in np.unique(groups)])
        n = len(worst)
        if n >= 2:
            level = worst.mean(0) - stats.t.ppf(1 - alpha, n - 1) * np.maximum(worst.std(0, ddof=1), FLOOR) * np.sqrt(1 + 1 / n)
            typical = np.all(whole >= level, axis=1)
    if threshold.startswith("dbox") or threshold.startswith("fbox"):  # the t bound on the decisions of the demos' worst successes
        from scipy import stats
        alpha = float(threshold[4:])
        values = nested if threshold.startswith("dbox") else np.asarray(mon.decide(ff), np.float64)
        ok = np.isfinite(values) & yy
        groups = fo[ok]
        worst = np.array([values[ok][groups == g].min() for g in np.unique(groups)])
        n = len(worst)
        if n >= 2:
            level = worst.mean() - stats.t.ppf(1 - alpha, n - 1) * max(worst.std(ddof=1), 1e-9) * np.sqrt(1 + 1 / n)
            shift = max(0.0, level)
    d = d - shift
    d = np.where(typical, d, np.minimum(d, -1e-3))
    judged = np.isfinite(nested)
    a, b = classifier.fit_platt(nested[judged] - shift, yy[judged]) if (yy[judged].any() and not yy[judged].all()) else (1.0, 0.0)
    p = 1 / (1 + np.exp(-(a * d + b)))
    if threshold.startswith("lib"):
        p = np.asarray(mon.probability(d), np.float64)
        if TWO_SLOPES:
            ok = np.isfinite(nested)
            nd, ny = nested[ok], yy[ok]
            a_pos = classifier.fit_platt(nd[nd >= 0], ny[nd >= 0])[0] if (ny[nd >= 0].any() and not ny[nd >= 0].all()) else a
            a_neg = classifier.fit_platt(nd[nd < 0], ny[nd < 0])[0] if (ny[nd < 0].any() and not ny[nd < 0].all()) else a
            p = 1 / (1 + np.exp(-np.where(d >= 0, a_pos, a_neg) * d))
    alarm = {}
    names = feature_names(evidence, sum(n.startswith("goal_log_likelihood_") for n in u["names"]))
    alarm_cols, levels = fit_alarm_levels(f[y], names, ALARM_MARGIN)
    if alarm_cols:  # the monitor's alarm: some running-minimum column of its set below its level, at any prefix
        idx = [names.index(c) for c in alarm_cols]
        prefix = u["test_prefix"][..., cols][..., idx]
        fired = np.any(np.nan_to_num(prefix, nan=np.inf) < levels, axis=-1)
        first = np.where(fired.any(1), fired.argmax(1), -1)
        alarm = {"alarm_success": float(np.mean(first[yt] >= 0)),
                 "alarm_early": float(np.mean((first[~yt] >= 0) & (first[~yt] < lengths[~yt] - 1))),
                 "flagged_by_end": float(np.mean((first[~yt] >= 0) | (d[~yt] < 0)))}
    return {**alarm, "f1": metrics.macro_f1(yt, d >= 0), "best": metrics.best_threshold_macro_f1(yt, d),
            "auc": metrics.roc_auc(yt, d), "rejected": float(np.mean(d[yt] < 0)), "caught": float(np.mean(d[~yt] < 0)),
            "p": p, "y": yt, "evidence": evidence}


def kernel_decisions(u) -> np.ndarray:
    """The kernel-ridge baseline's decisions on the unit's test executions, fitted on its training executions."""
    from cflow_jax.data.demos import Demos
    from cflow_jax.experiments.kernel_classifier import fit_kernel_ridge

    n = int(u["train_labels"].sum())
    train = Demos(x=u["train_x"], lengths=u["train_lengths"])
    fitted = fit_kernel_ridge(train[np.arange(n)], train[np.arange(n, len(u["train_labels"]))])
    return fitted.decision_function(Demos(x=u["test_x"], lengths=u["test_lengths"]))


def _cell(values) -> str:
    iv = interval(values)
    return f"{iv['mean']:.3f}" + ("" if iv["ci95"] is None else f" ± {iv['ci95']:.3f}")


def report(units, rules, margin) -> str:
    groups = defaultdict(list)
    for u in units:
        groups[(u["protocol"], u["model"], u["train_size"])].append(u)
    lines = []
    for (protocol, model, size), mine in sorted(groups.items()):
        lines.append(f"\n### {protocol} {model} train {size} ({len(mine)} units)\n")
        lines.append("| rule | macro-F1 | best-threshold | gap | ROC AUC | ECE | rejected | caught | chosen |\n|---|---|---|---|---|---|---|---|---|")
        first = None
        knn = [metrics.macro_f1(u["test_labels"], u["knn_decisions"] >= 0) for u in mine]
        kernel_d = [kernel_decisions(u) for u in mine]
        kernel = [metrics.macro_f1(u["test_labels"], d >= 0) for u, d in zip(mine, kernel_d)]
        paired = []
        for r in rules:
            rs = [score(u, r, margin) for u in mine]
            f1s = np.array([x["f1"] for x in rs])
            if first is None:
                first = f1s
            else:
                paired.append(f"- {r} - {rules[0]}: {_cell(f1s - first)}")
            paired.append(f"- {r} - knn-dtw: {_cell(f1s - np.array(knn))}")
            paired.append(f"- {r} - kernel-ridge: {_cell(f1s - np.array(kernel))}")
            p, y = np.concatenate([x["p"] for x in rs]), np.concatenate([x["y"] for x in rs])
            chosen = defaultdict(int)
            for x in rs:
                chosen[x["evidence"]] += 1
            lines.append(f"| {r} | {_cell([x['f1'] for x in rs])} | {np.mean([x['best'] for x in rs]):.3f} | "
                         f"{np.mean([x['best'] - x['f1'] for x in rs]):.3f} | {np.mean([x['auc'] for x in rs]):.3f} | {ece(p, y):.3f} | "
                         f"{np.mean([x['rejected'] for x in rs]):.3f} | {np.mean([x['caught'] for x in rs]):.3f} | "
                         + " ".join(f"{k}:{v}" for k, v in sorted(chosen.items())) + " |")
        lines.append(f"| knn-dtw | {_cell(knn)} | | | {np.mean([metrics.roc_auc(u['test_labels'], u['knn_decisions']) for u in mine]):.3f} | | | | |")
        lines.append(f"| kernel-ridge | {_cell(kernel)} | | | {np.mean([metrics.roc_auc(u['test_labels'], d) for u, d in zip(mine, kernel_d)]):.3f} | | | | |")
        lines.append("\nPaired macro-F1 differences (per unit, 95 % t interval):\n")
        lines += paired
    return "\n".join(lines)


def alarm_report(units, rule: str, margin: float) -> str:
    """Per protocol, model, size and family: successes ever alarmed, failures alarmed before their
    last keyframe, failures flagged by the end (alarm or verdict)."""
    lines = ["| protocol | model | train | family | successes ever alarmed | failures alarmed early | flagged by the end | units with an alarm |",
             "|---|---|---|---|---|---|---|---|"]
    groups = defaultdict(list)
    for u in units:
        groups[(u["protocol"], u["model"], u["train_size"], u["family"])].append(score(u, rule, margin))
    for (protocol, model, size, family), rs in sorted(groups.items()):
        with_alarm = [r for r in rs if "alarm_success" in r]
        if with_alarm:
            cells = [f"{np.mean([r[k] for r in with_alarm]):.3f}" for k in ("alarm_success", "alarm_early", "flagged_by_end")]
            lines.append(f"| {protocol} | {model} | {size} | {family} | " + " | ".join(cells) + f" | {len(with_alarm)}/{len(rs)} |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("units", nargs="+")
    ap.add_argument("--rules", nargs="+", default=["contrast:midway", "contrast:anchor"])
    ap.add_argument("--margin", type=float, default=1.0)
    ap.add_argument("--two-slopes", action="store_true")
    ap.add_argument("--alarms", action="store_true", help="the alarms of the first rule, per family")
    ap.add_argument("--criterion", default="f1", help="f1, auc, mean or logloss, optionally @MARGIN (keep the first candidate)")
    args = ap.parse_args(argv)
    global CRITERION, TWO_SLOPES
    CRITERION = args.criterion
    TWO_SLOPES = args.two_slopes
    units = [u for path in args.units for u in pickle.loads(open(path, "rb").read())]
    print(alarm_report(units, args.rules[0], args.margin) if args.alarms else report(units, args.rules, args.margin))


if __name__ == "__main__":
    main()
