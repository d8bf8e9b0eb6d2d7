"""Probe (a negative result): the 2-D monitor's bias re-chosen to maximise the training macro-F1.

The "2d" rule is a class-balanced logistic regression whose decision boundary sits at 0. This
probe moves the boundary, after the fit, to the threshold that maximises the macro-F1 of the
rule's own training decisions (out-of-fold ones for a cross-fitted monitor; ``fit_threshold``,
as the "1d" rule picks its threshold), everywhere the library fits a "2d" rule (the monitor and
the "auto" feature choice), and runs the monitoring experiment with it. Compare its run
against a run of the same command without the probe (same keys: same models and splits):

    .venv/bin/python benchmarks/probes/f1_threshold.py experiment monitoring --shapes BendedLine \\
        DoubleBendedLine Trapezoid Worm heee Saeghe RShape LShape --models hmm cflow \\
        --num-states 3 5 7 --repeats 2 --feature-set auto --out results/probe_f1
"""

from __future__ import annotations

import sys

import jax.numpy as jnp
import numpy as np

from cflow_jax.monitor import classifier
from cflow_jax.monitor import feature_choice
from cflow_jax.monitor import one_model as monitor_fit

_logistic_rule = classifier.fit_rule


def f1_threshold_rule(kind, features, labels, l2, dtype):
    rule = _logistic_rule(kind, features, labels, l2, dtype)
    if kind != "2d":
        return rule
    decisions = rule.decide(features)  # training rows: inside the rule's clip range
    threshold = classifier.fit_threshold(np.asarray(decisions), labels)
    return rule._replace(bias=jnp.asarray(float(rule.bias) - threshold, rule.bias.dtype))


if __name__ == "__main__":
    monitor_fit.fit_rule = f1_threshold_rule
    feature_choice.fit_rule = f1_threshold_rule
    from cflow_jax.cli import main

    sys.exit(main(sys.argv[1:]))
