"""The goal Gaussian of the monitoring features: where the successes of a skill end.

The training positives' last keyframes get one full-covariance Gaussian in a model's
standardised units z = (x - shift) / scale, shrunk toward the identity with
``GOAL_PRIOR_COUNT`` pseudo-observations as the Gaussian HMM's covariance prior is (its
M-step with K = 1). Two kinds of column score a keyframe under it, both in data units: the
joint log-density, and its marginals by dimension, log N(z_d; m_d, C_dd) - log scale_d
(their sum is the log-density of the diagonal Gaussian). ``cflow_jax.monitor.features``
builds the feature sets from them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from cflow_jax.data.demos import Demos
from cflow_jax.emissions.gaussian import GaussianParams, gaussian_log_prob, weighted_moments

Array = jax.Array

__all__ = ["GOAL_PRIOR_COUNT", "GoalModel", "fit_goal_standardised", "goal_dimension_log_likelihoods", "goal_log_likelihood"]

GOAL_PRIOR_COUNT = 1.0
"""Pseudo-observations of an identity covariance (standardised units) in the goal Gaussian."""


@struct.dataclass
class GoalModel:
    """A Gaussian of the last keyframe of a success, in the model's standardised units.

    mean: (D,); scale_tril: (D, D) lower Cholesky factor of the covariance.
    """

    mean: Array
    scale_tril: Array


@jax.jit
def fit_goal_standardised(shift: Array, scale: Array, demos: Demos) -> GoalModel:
    """The goal Gaussian of the demos' last keyframes, standardised by (D,) shift and scale:
    mean and covariance (S + GOAL_PRIOR_COUNT I) / (R + GOAL_PRIOR_COUNT), S the scatter
    about the mean. demos: checked Demos (R, T_max, D); rows of length 0 (padding) count for nothing."""
    last = jnp.take_along_axis(demos.x, jnp.maximum(demos.lengths - 1, 0)[:, None, None], axis=1)[:, 0]
    z = (last - shift) / scale  # (R, D)
    d = z.shape[1]
    unused = GaussianParams(means=jnp.zeros((1, d), z.dtype), scale_trils=jnp.eye(d, dtype=z.dtype)[None])  # every end is "reached"
    weights = (demos.lengths > 0).astype(z.dtype)[:, None]
    one = weighted_moments(z, weights, 0.0, GOAL_PRIOR_COUNT, unused)  # the Gaussian HMM's M-step, K = 1
    return GoalModel(mean=one.means[0], scale_tril=one.scale_trils[0])


def goal_log_likelihood(shift: Array, scale: Array, goal: GoalModel, x: Array) -> Array:
    """log N(x; goal) in data units for every keyframe. (R, T, D) -> (R, T)."""
    z = (x - shift) / scale
    return gaussian_log_prob(goal.mean[None], goal.scale_tril[None], z)[..., 0] - jnp.sum(jnp.log(scale))


def goal_dimension_log_likelihoods(shift: Array, scale: Array, goal: GoalModel, x: Array) -> Array:
    """log N(x_d; the goal's marginal d) in data units for every keyframe. (R, T, D) -> (R, T, D)."""
    z = (x - shift) / scale
    sd = jnp.sqrt(jnp.sum(goal.scale_tril**2, axis=1))  # C_dd = sum_j L_dj^2
    return jax.scipy.stats.norm.logpdf(z, goal.mean, sd) - jnp.log(scale)
