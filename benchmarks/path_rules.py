"""Scores monitor rules on captured held-out rows (``capture_path_features.py``), in seconds.

Not a test. For each captured unit: a "2d" rule on a subset of the columns (the classifier's
training rows are the unit's out-of-fold features), its calibrated probability (Platt's scaling
on nested decisions, with or without an intercept) and the alarm rules, scored on the unit's
test executions. Prints macro-F1 per family, pooled F1 / AUC, the pooled expected calibration
error (every unit's test probabilities in one reliability diagram) and alarm rates.

    PYTHONPATH=. .venv/bin/python benchmarks/path_rules.py /tmp/capture_tune/units.pkl
"""

from __future__ import annotations

import argparse
import pickle
from statistics import NormalDist

import numpy as np

from cflow_jax import metrics
from cflow_jax.monitor_classifier import fit_platt, fit_rule, nested_decisions

SETS = {
    "goal_dims": ("log_likelihood_per_keyframe", "log_terminal_probability", "goal*"),
    "path": ("log_likelihood_per_keyframe", "log_terminal_probability", "goal*", "progress_deviation", "worst_stretch_deviation", "goal_model_log_likelihood"),
    "contrast": ("log_likelihood_per_keyframe", "log_terminal_probability", "goal*", "progress_deviation", "worst_stretch_deviation",
                 "goal_model_log_likelihood", "log_likelihood_ratio", "log_likelihood_ratio_per_keyframe", "min_log_likelihood_ratio",
                 "log_likelihood_ratio_cusum"),
    "ratio": ("log_likelihood_ratio_per_keyframe", "min_log_likelihood_ratio", "log_likelihood_ratio_cusum"),
    "ratio_goal": ("log_terminal_probability", "goal*", "log_likelihood_ratio_per_keyframe", "min_log_likelihood_ratio", "log_likelihood_ratio_cusum"),
    "thesis_ratio": ("log_likelihood_per_keyframe", "log_terminal_probability", "log_likelihood_ratio_per_keyframe", "min_log_likelihood_ratio"),
}
FAMILIES = ("truncation", "end_offset", "detour", "time_warp")


def cols(names, spec):
    out = []
    for s in spec:
        if s == "goal*":
            out += [i for i, n in enumerate(names) if n.startswith("goal_log_likelihood_")]
        else:
            out.append(names.index(s))
    return out


def ece(p, y, bins=10):
    idx = np.minimum((p * bins).astype(int), bins - 1)
    return float(sum(abs(p[idx == b].mean() - y[idx == b].mean()) * np.mean(idx == b) for b in range(bins) if np.any(idx == b)))


def choose_l2(f, y, folds, grid):
    best, best_score = grid[0], -np.inf
    for l2 in grid:
        d = nested_decisions(f, y, folds, l2, None)
        ok = np.isfinite(d)
        score = metrics.roc_auc(y[ok], d[ok]) + metrics.macro_f1(y[ok], d[ok] >= 0)
        if score > best_score + 1e-9:
            best, best_score = l2, score
    return best


def score_rule(units, spec, l2, intercept=False):
    per_family = {f: [] for f in FAMILIES}
    ps, ys, aucs = [], [], []
    for u in units:
        c = cols(u["names"], spec)
        f, y, folds = u["train_features"][:, c], u["train_labels"], u["train_folds"]
        lam = choose_l2(f, y, folds, (0.01, 0.1, 1.0, 10.0)) if l2 == "auto" else l2
        rule = fit_rule("2d", f, y, lam, None)
        whole = u["test_prefix"][np.arange(len(u["test_lengths"])), u["test_lengths"] - 1][:, c]
        d = rule.decide(whole)
        nd = nested_decisions(f, y, folds, lam, None)
        ok = np.isfinite(nd)
        a, b = fit_platt(nd[ok], y[ok], intercept=intercept)
        p = 1 / (1 + np.exp(-(a * d + b)))
        yt = u["test_labels"]
        per_family[u["family"]].append(metrics.macro_f1(yt, p >= 0.5))
        aucs.append(metrics.roc_auc(yt, d))
        ps.append(p)
        ys.append(yt)
    p, y = np.concatenate(ps), np.concatenate(ys)
    fam = {k: float(np.mean(v)) for k, v in per_family.items() if v}
    return fam, float(np.mean([x for v in per_family.values() for x in v])), float(np.mean(aucs)), ece(p, y)


ALARM = ("progress_deviation", "worst_stretch_deviation", "log_likelihood_ratio_cusum")


def alarm_rates(units, columns, false_rate, rule="normal", spread_floor=0.5):
    succ, early, delay = [], {f: [] for f in FAMILIES}, []
    for u in units:
        idx = [u["names"].index(c) for c in columns]
        pos = u["train_features"][u["train_labels"]][:, idx]
        if rule == "normal":
            q = NormalDist().inv_cdf(1 - false_rate / len(idx))
            level = pos.mean(0) - q * np.maximum(pos.std(0, ddof=1), spread_floor)
        else:  # the worst training success, less a margin of spread_floor spreads
            level = pos.min(0) - spread_floor * np.maximum(pos.std(0, ddof=1), 0.5)
        pre = u["test_prefix"][..., idx]
        fired = np.any(np.nan_to_num(pre, nan=np.inf) < level, axis=-1)  # (M, T)
        first = np.where(fired.any(1), fired.argmax(1), -1)
        y, n = u["test_labels"], u["test_lengths"]
        succ.append(np.mean(first[y] >= 0))
        nm = ~y
        early[u["family"]].append(np.mean((first[nm] >= 0) & (first[nm] < n[nm] - 1)))
        if u["family"] == "detour":
            for a, o in zip(first[nm], u["onsets"]):
                if a >= 0 and o >= 0:
                    delay.append(a - o)
    return float(np.mean(succ)), {k: float(np.mean(v)) for k, v in early.items() if v}, (float(np.median(delay)) if delay else None)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("units", nargs="+")
    ap.add_argument("--model")
    args = ap.parse_args(argv)
    units = [u for path in args.units for u in pickle.loads(open(path, "rb").read())]
    if args.model:
        units = [u for u in units if u["model"] == args.model]
    print(f"{len(units)} units")
    print("| set | l2 | intercept | " + " | ".join(FAMILIES) + " | pooled F1 | AUC | pooled ECE |\n|---" * 1 + "|---" * (6 + len(FAMILIES)) + "|")
    for name, spec in SETS.items():
        for l2 in (0.01, 1.0, "auto"):
            for intercept in (False, True):
                fam, f1, auc, e = score_rule(units, spec, l2, intercept)
                print(f"| {name} | {l2} | {intercept} | " + " | ".join(f"{fam.get(f, float('nan')):.3f}" for f in FAMILIES) + f" | {f1:.3f} | {auc:.3f} | {e:.3f} |")
    print("\nalarms: columns, rule, rate, floor -> successes ever alarmed, near-misses alarmed early per family, detour delay")
    for columns in (ALARM[:2], ALARM, ALARM[2:], ALARM[:1]):
        for rule, rate, floor in (("normal", 0.05, 0.5), ("normal", 0.01, 0.5), ("normal", 0.05, 1.0), ("min", None, 0.5), ("min", None, 1.0)):
            s, e, dl = alarm_rates(units, columns, rate, rule, floor)
            print(f"{'+'.join(c.split('_')[0] for c in columns)} {rule} {rate} {floor}: success {s:.3f}; " + ", ".join(f"{k} {v:.2f}" for k, v in e.items()) + f"; delay {dl}")


if __name__ == "__main__":
    main()
