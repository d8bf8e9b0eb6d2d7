"""Probe: the 1-NN DTW decision as one more column of the default monitor's rule, on captured units.

Not a test. On the time-warp family the knn-dtw baseline beats the default monitor by about 0.1
macro-F1 (docs/monitoring_paths.md). This asks whether the monitor would win it back by taking
the 1-NN's decision (log distance to the nearest near-miss minus to the nearest success, DTW on
keyframes standardised by the training successes) as a column beside its own. Each captured unit
(``capture_path_features.py``) holds its out-of-fold training rows; the 1-NN column of a training
row is computed out of fold too (its references: the other folds' successes and near-misses), and
of a test execution against every training execution. Both monitors are the "2d" rule of
``cj.fit_monitor`` (``monitor.classifier.fit_rule``, default L2) on the same rows; the score is
macro-F1 of decision >= 0 per family, mean ± 95 % t interval over units, and the paired
difference of the two.

    PYTHONPATH=. .venv/bin/python benchmarks/probes/knn_column.py /work/runs/cap_tune/units.pkl --set contrast
"""

from __future__ import annotations

import argparse
import pickle

import jax.numpy as jnp
import numpy as np

from cflow_jax import metrics
from cflow_jax.experiments.knn_dtw import fit_knn_dtw
from cflow_jax.experiments.monitoring_report import interval
from cflow_jax.monitor.classifier import DEFAULT_L2, fit_rule
from cflow_jax.monitor.features import feature_names

from capture_path_features import unit_split

FAMILIES = ("truncation", "end_offset", "detour", "time_warp")


def knn_columns(u: dict) -> tuple[np.ndarray, np.ndarray]:
    """((R_train,) out-of-fold 1-NN decisions of the training rows, (R_test,) of the test executions)."""
    train, test = unit_split(u["shape"], u["family"], u["repeat"])
    rows = train.success.concatenate(train.near_miss)  # the order of fit_monitor's rows
    y, folds = u["train_labels"], u["train_folds"]
    assert len(rows) == len(y) and np.array_equal(y, np.r_[np.ones(len(train.success), bool), np.zeros(len(train.near_miss), bool)])
    oof = np.full(len(y), np.nan)
    for f in np.unique(folds):
        inside, refs = folds == f, folds != f
        knn = fit_knn_dtw(rows[np.flatnonzero(refs & y)], rows[np.flatnonzero(refs & ~y)])
        oof[inside] = knn.decision_function(rows[np.flatnonzero(inside)])
    return oof, u["knn_decisions"] if "knn_decisions" in u else fit_knn_dtw(train.success, train.near_miss).decision_function(
        test.success.concatenate(test.near_miss))


def f1_of_rule(train_f, y, test_f, yt) -> float:
    rule = fit_rule("2d", train_f, y, DEFAULT_L2, jnp.float64 if jnp.zeros(()).dtype == jnp.float64 else jnp.float32)
    return metrics.macro_f1(yt, rule.decide(test_f) >= 0)


def score_unit(u: dict, feature_set: str) -> tuple[float, float, float]:
    """(macro-F1 of the set's rule, of the set's rule with the 1-NN column, of the 1-NN alone) on
    the unit's test executions."""
    dim = sum(n.startswith("goal_log_likelihood_") for n in u["names"])
    cols = [u["names"].index(n) for n in feature_names(feature_set, dim)]
    f, y = u["train_features"][:, cols], u["train_labels"]
    lengths, yt = u["test_lengths"], u["test_labels"]
    whole = u["test_prefix"][np.arange(len(lengths)), lengths - 1][:, cols]
    oof, test_knn = knn_columns(u)
    base = f1_of_rule(f, y, whole, yt)
    more = f1_of_rule(np.c_[f, oof], y, np.c_[whole, test_knn], yt)
    return base, more, metrics.macro_f1(yt, test_knn >= 0)


def _cell(values) -> str:
    iv = interval(values)
    return f"{iv['mean']:.3f}" + ("" if iv["ci95"] is None else f" ± {iv['ci95']:.3f}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("units")
    ap.add_argument("--set", default="contrast")
    args = ap.parse_args(argv)
    units = pickle.loads(open(args.units, "rb").read())
    for kind in sorted({u["model"] for u in units}):
        mine = [u for u in units if u["model"] == kind]
        scores = [score_unit(u, args.set) for u in mine]
        print(f"\n### {kind} ({len(mine)} units), set {args.set!r}\n")
        print("| rule | " + " | ".join(FAMILIES) + " | pooled |\n|---|" + "---|" * (len(FAMILIES) + 1))
        for label, i in ((args.set, 0), (f"{args.set} + 1-NN column", 1), ("1-NN alone", 2)):
            fam = [_cell([s[i] for s, u in zip(scores, mine) if u["family"] == f]) for f in FAMILIES]
            print(f"| {label} | " + " | ".join(fam) + f" | {_cell([s[i] for s in scores])} |")
        diffs = [_cell([s[1] - s[0] for s, u in zip(scores, mine) if u["family"] == f]) for f in FAMILIES]
        print("| column - set | " + " | ".join(diffs) + f" | {_cell([s[1] - s[0] for s in scores])} |")


if __name__ == "__main__":
    main()
