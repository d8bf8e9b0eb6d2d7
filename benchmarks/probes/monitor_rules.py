"""Probe (a negative result): other classifiers and thresholds on the default monitor's own features.

Runs ``cflow-jax experiment monitoring`` with the arguments given (``--out DIR`` among them)
and keeps, for every unit and family, the out-of-fold training features and the fold models'
test features of the fold-model monitor (``DIR/features.pkl``; a rerun reads them back instead
of fitting). Then, per model kind and family, the macro-F1 (mean over units and K, NM
negatives) of the library's rule, the logistic regression, against rules fitted on the same
rows: its decision moved to other thresholds (the midpoint of the training margin, equal z
distance from the two classes, the midpoint of the class means or medians), stronger L2,
linear discriminant analysis (shrinkage 0.1 / 0.5 / 0.9) and Gaussian naive Bayes
(variance floors 0.01 / 0.1 / 1, standardised units), the same features standardised and
clipped to their training range as the library's rule clips them; and how the errors lie:
how many false successes exceed every training near-miss in some feature, how many false
failures fall below every training success.

    .venv/bin/python benchmarks/probes/monitor_rules.py experiment monitoring --models hmm cflow \\
        --feature-set goal_dims --repeats 5 --out results/probe_rules
"""

from __future__ import annotations

import pickle
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from cflow_jax import metrics
from cflow_jax.monitor.classifier import DEFAULT_L2, feature_scaling

FAMILIES = ("truncation", "end_offset", "detour", "time_warp")


def capture(argv: list[str], path: Path) -> dict:
    """Runs the CLI with ``evaluate_family`` wrapped to keep its inputs: {(shape, model, repeat, family): inputs}."""
    import cflow_jax.experiments.monitoring as monitoring
    from cflow_jax.cli import main

    kept, unit = {}, {}
    evaluate, run_unit = monitoring.evaluate_family, monitoring.run_unit

    def keep_inputs(family, full, oof, folds, num_states, num_test, feature_set="thesis"):
        kept[(*unit["key"], family)] = dict(oof=oof, folds=folds, num_states=tuple(num_states), num_test=num_test, feature_set=feature_set)
        return evaluate(family, full, oof, folds, num_states, num_test, feature_set=feature_set)

    def named_unit(shape, kind, repeat, protocol, progress=False):
        unit["key"] = (monitoring.shape_name(shape), kind, repeat)
        return run_unit(shape, kind, repeat, protocol, progress)

    monitoring.evaluate_family, monitoring.run_unit = keep_inputs, named_unit
    main(argv)
    with open(path, "wb") as f:
        pickle.dump(kept, f)
    return kept


def monitors(kept: dict):
    """Yields (model, family, train positives, train negatives, test features (R, F), labels (R,), feature set) per unit and K."""
    for (_, model, _, family), c in kept.items():
        if c["oof"] is None:
            continue
        y = np.r_[np.ones(c["num_test"][0], bool), np.zeros(c["num_test"][1], bool)]
        for k in c["num_states"]:
            pos, neg = c["oof"]["pos"][k], c["oof"][f"nm/{family}"][k]
            tests = [np.concatenate([f["test/pos"][k], f[f"test/nm/{family}"][k]]) for f in c["folds"]]
            if all(a is not None and np.all(np.isfinite(a)) for a in (pos, neg, *tests)):
                yield model, family, pos, neg, np.mean(tests, axis=0), y, c["feature_set"]


def _standardised(pos, neg, test):
    """The rows standardised as the library's "2d" rule does, test rows clipped to the training range."""
    mean, scale, low, high = feature_scaling(np.concatenate([pos, neg]))
    return (pos - mean) / scale, (neg - mean) / scale, (np.clip(test, low, high) - mean) / scale


def lda(pos, neg, test, shrinkage):
    zp, zn, zt = _standardised(pos, neg, test)
    mp, mn = zp.mean(0), zn.mean(0)
    cov = 0.5 * (np.cov(zp.T, bias=True) + np.cov(zn.T, bias=True))
    w = np.linalg.solve((1 - shrinkage) * cov + shrinkage * np.eye(len(mp)), mp - mn)
    return (zt - 0.5 * (mp + mn)) @ w


def naive_bayes(pos, neg, test, floor):
    zp, zn, zt = _standardised(pos, neg, test)

    def log_density(z):
        var = np.maximum(z.var(0), floor)
        return -0.5 * ((zt - z.mean(0)) ** 2 / var + np.log(var)).sum(1)

    return log_density(zp) - log_density(zn)


def thresholds(train_pos, train_neg) -> dict:
    """Alternative places for the LR's boundary, from its training decisions: {name: c}, success iff d >= c."""
    lo, hi = train_neg.max(), train_pos.min()
    sp, sn = train_pos.std() + 1e-12, train_neg.std() + 1e-12
    return {
        "LR, boundary at the training margin's midpoint": 0.5 * (lo + hi) if hi > lo else 0.0,
        "LR, boundary at equal z from both classes": (train_pos.mean() * sn + train_neg.mean() * sp) / (sp + sn),
        "LR, boundary midway between the class means": 0.5 * (train_pos.mean() + train_neg.mean()),
        "LR, boundary midway between the class medians": 0.5 * (np.median(train_pos) + np.median(train_neg)),
    }


def report(kept: dict) -> None:
    from cflow_jax.monitor import fit_monitor_from_features

    f1 = defaultdict(list)
    errors = defaultdict(lambda: np.zeros(4, int))
    for model, family, pos, neg, test, y, feature_set in monitors(kept):
        def score(name, decision):
            f1[(model, family, name)].append(metrics.macro_f1(y, decision >= 0))

        def lr_decisions(rows, l2=DEFAULT_L2):
            mon = fit_monitor_from_features(pos, neg, features="2d", l2=l2, feature_set=feature_set)
            return [np.asarray(mon.decide(r), np.float64) for r in rows]

        d, train_pos, train_neg = lr_decisions((test, pos, neg))
        score("LR (the library's rule)", d)
        f1[(model, family, "oracle: best threshold on the test decisions")].append(metrics.best_threshold_macro_f1(y, d))
        for name, c in thresholds(train_pos, train_neg).items():
            score(name, d - c)
        false_success, false_failure = ~y & (d >= 0), y & (d < 0)
        errors[(model, family)] += [false_success.sum(), (false_success & np.any(test > neg.max(0), axis=1)).sum(),
                                    false_failure.sum(), (false_failure & np.any(test < pos.min(0), axis=1)).sum()]
        for l2 in (1e-1, 1.0):
            score(f"LR, L2 {l2:g}", lr_decisions((test,), l2)[0])
        for s in (0.1, 0.5, 0.9):
            score(f"LDA, shrinkage {s:g}", lda(pos, neg, test, s))
        for floor in (0.01, 0.1, 1.0):
            score(f"Gaussian naive Bayes, variance floor {floor:g}", naive_bayes(pos, neg, test, floor))
    models = sorted({k[0] for k in f1})
    families = [f for f in FAMILIES if any(k[1] == f for k in f1)]
    names = list(dict.fromkeys(k[2] for k in f1))
    for model in models:
        print(f"\n## {model}: macro-F1, mean over units and K ({len(f1[(model, families[0], names[0])])} monitors per family)\n")
        print("| rule | " + " | ".join(families) + " |\n|---|" + "---|" * len(families))
        for name in names:
            print(f"| {name} | " + " | ".join(f"{np.mean(f1[(model, f, name)]):.3f}" for f in families) + " |")
        print("\nerrors of the LR: false successes (of them above every training near-miss in some feature), "
              "false failures (of them below every training success in some feature)")
        for f in families:
            e = errors[(model, f)]
            print(f"- {f}: {e[0]} ({e[1]}), {e[2]} ({e[3]})")


if __name__ == "__main__":
    argv = sys.argv[1:]
    if "--out" not in argv:
        raise SystemExit("pass the monitoring experiment's arguments with --out DIR")
    path = Path(argv[argv.index("--out") + 1]) / "features.pkl"
    if path.exists():
        with open(path, "rb") as f:
            kept = pickle.load(f)
    else:
        kept = capture(argv, path)
    report(kept)
