"""Probe (a negative result): the goal log-likelihood as a Student-t log-density (nu = 1).

The goal column (``feature_set="goal"``) costs detours on set A; one reading was that fold
goals fitted on one demonstration make out-of-fold goal values heavy-tailed. A Student-t with
nu = 1 and the goal Gaussian's mean and scale compresses exactly those tails
(log t = const - (nu + D)/2 log(1 + m / nu), m the Mahalanobis distance squared). This probe
swaps it in for the Gaussian log-density and runs the monitoring experiment; compare with the
same command without the probe (same keys: the same models and splits):

    .venv/bin/python benchmarks/probes/goal_student_t.py experiment monitoring --shapes BendedLine \\
        DoubleBendedLine Trapezoid Worm heee Saeghe RShape LShape --models hmm cflow \\
        --num-states 3 5 7 --repeats 2 --feature-set goal --out results/probe_goal_t
"""

from __future__ import annotations

import sys

import jax.numpy as jnp
from jax.scipy.special import gammaln

from cflow_jax.emissions.gaussian import gaussian_log_prob
from cflow_jax.monitor import features as monitoring_features

NU = 1.0


def student_t_goal_log_likelihood(shift, scale, goal, x):
    """log t_nu(x; goal mean, goal scale) in data units for every keyframe. (R, T, D) -> (R, T)."""
    z = (x - shift) / scale
    d = z.shape[-1]
    log_det = 2 * jnp.sum(jnp.log(jnp.diag(goal.scale_tril)))
    log_gauss = gaussian_log_prob(goal.mean[None], goal.scale_tril[None], z)[..., 0]
    mahalanobis2 = -2 * log_gauss - log_det - d * jnp.log(2 * jnp.pi)
    log_t = gammaln((NU + d) / 2) - gammaln(NU / 2) - d / 2 * jnp.log(NU * jnp.pi) - log_det / 2 - (NU + d) / 2 * jnp.log1p(mahalanobis2 / NU)
    return log_t - jnp.sum(jnp.log(scale))


if __name__ == "__main__":
    monitoring_features.goal_log_likelihood = student_t_goal_log_likelihood  # the name prefix_features_of calls
    from cflow_jax.cli import main

    sys.exit(main(sys.argv[1:]))
