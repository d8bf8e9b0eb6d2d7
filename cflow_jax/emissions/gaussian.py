"""Full-covariance Gaussian emissions: log p(x | s = k) = N(x; mu_k, L_k L_k^T).

Parameters (a pytree): means (K, D) and scale_trils (K, D, D), the lower Cholesky
factors of the covariances. The M-step is closed form; covariances get a floor
``min_covar * I`` and, with ``covariance_prior > 0``, shrink toward the identity (the
data are standardised, so the identity is the data's own scale) as a MAP estimate with
that many pseudo-observations. Both keep every state positive-definite on tiny data,
where hmmlearn stops with "covars must be symmetric, positive-definite".
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import ClassVar

import jax
import jax.numpy as jnp
from flax import struct
from jax.scipy.linalg import solve_triangular

from cflow_jax.emissions._distrax import distrax as load_distrax
from cflow_jax.emissions.base import EmissionFamily, HMMConfig

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class GaussianHMMConfig(HMMConfig):
    """Gaussian HMM. See HMMConfig for the EM settings.

    min_covar: floor added to each covariance's diagonal (standardised units).
    covariance_prior: pseudo-observations of an identity covariance (0 = maximum likelihood).
    """

    TRAINING_FIELDS: ClassVar[tuple] = HMMConfig.TRAINING_FIELDS + ("min_covar", "covariance_prior")

    min_covar: float = 1e-3
    covariance_prior: float = 1.0

    def __post_init__(self):
        super().__post_init__()
        if self.min_covar < 0 or self.covariance_prior < 0:
            raise ValueError("min_covar and covariance_prior must be >= 0")


@struct.dataclass
class GaussianParams:
    """means: (K, D); scale_trils: (K, D, D) lower Cholesky factors of the covariances."""

    means: Array
    scale_trils: Array

    @property
    def covariances(self) -> Array:
        return self.scale_trils @ jnp.swapaxes(self.scale_trils, -1, -2)


def gaussian_log_prob(means: Array, scale_trils: Array, x: Array) -> Array:
    """log N(x; mu_k, L_k L_k^T) for all k. Shapes: (K, D), (K, D, D), (..., D) -> (..., K).

    Computed as |L_k^{-1} (x - mu_k)|^2 with the K small triangular inverses formed once:
    one (N, D) @ (D, D) product per state (a loop over states, not a batched triangular
    solve, which XLA runs ~20x slower on CPU). Subtracting the mean before the product
    keeps the result as accurate as the solve (no expansion of the square).
    """
    batch_shape = x.shape[:-1]
    dim = x.shape[-1]
    dtype = jnp.result_type(means, scale_trils, x)
    points = x.reshape(-1, dim).astype(dtype)
    eye = jnp.broadcast_to(jnp.eye(dim, dtype=dtype), scale_trils.shape)
    inv_trils = solve_triangular(scale_trils.astype(dtype), eye, lower=True)  # (K, D, D) L_k^{-1}

    def one_state(args):
        mean, inv_tril = args
        y = (points - mean) @ inv_tril.T  # (N, D)
        return jnp.sum(y * y, axis=-1)

    maha = jax.lax.map(one_state, (means.astype(dtype), inv_trils))  # (K, N)
    half_log_det = jnp.sum(jnp.log(jnp.diagonal(scale_trils, axis1=-2, axis2=-1)), axis=-1).astype(dtype)
    out = -0.5 * maha.T - half_log_det - 0.5 * dim * math.log(2 * math.pi)
    return out.reshape(*batch_shape, means.shape[0])


def weighted_moments(x: Array, weights: Array, min_covar: float, prior: float, previous: GaussianParams) -> GaussianParams:
    """Closed-form weighted mean and covariance per state. Shapes: (N, D), (N, K) -> params (K, ...)."""
    dim = x.shape[-1]
    counts = jnp.sum(weights, axis=0)  # (K,)
    safe = jnp.maximum(counts, 1e-12)
    means = (weights.T @ x) / safe[:, None]
    diff = x[:, None, :] - means[None, :, :]  # (N, K, D)
    scatter = jnp.einsum("nk,nkd,nke->kde", weights, diff, diff)
    eye = jnp.eye(dim, dtype=x.dtype)
    cov = (scatter + prior * eye) / (counts + prior)[:, None, None] if prior > 0 else scatter / safe[:, None, None]
    cov = 0.5 * (cov + jnp.swapaxes(cov, -1, -2)) + min_covar * eye
    trils = jnp.linalg.cholesky(cov)
    # A state that no keyframe reaches keeps its previous parameters.
    reached = counts > 1e-8
    means = jnp.where(reached[:, None], means, previous.means)
    trils = jnp.where(reached[:, None, None] & jnp.all(jnp.isfinite(trils), axis=(1, 2))[:, None, None], trils, previous.scale_trils)
    return GaussianParams(means=means, scale_trils=trils)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _init_moments(min_covar: float, prior: float, x: Array, weights: Array) -> GaussianParams:
    k, d = weights.shape[1], x.shape[1]
    start = GaussianParams(jnp.zeros((k, d), x.dtype), jnp.broadcast_to(jnp.eye(d, dtype=x.dtype), (k, d, d)))
    return weighted_moments(x, weights, min_covar, prior, start)


def init_params(config: GaussianHMMConfig, key, x: Array, weights: Array) -> GaussianParams:
    # One compiled program: called outside jit (as em.initial_model does), op-by-op
    # dispatch of the moments and the Cholesky costs ~0.6 s of compilation per fit.
    del key
    return _init_moments(float(config.min_covar), float(config.covariance_prior), x, weights)


def log_prob(config: GaussianHMMConfig, params: GaussianParams, x: Array) -> Array:
    del config
    return gaussian_log_prob(params.means, params.scale_trils, x)


def init_optimizer(config, params):
    return ()


def m_step(config: GaussianHMMConfig, params: GaussianParams, opt_state, x: Array, weights: Array, keys):
    del keys
    return weighted_moments(x, weights, config.min_covar, config.covariance_prior, params), opt_state


def sample(config: GaussianHMMConfig, params: GaussianParams, key, states: Array) -> Array:
    """One draw of x | s per entry of states (N,) int: N(mu_s, L_s L_s^T) (distrax.MultivariateNormalTri). -> (N, D)."""
    del config
    distrax = load_distrax()

    return distrax.MultivariateNormalTri(loc=params.means[states], scale_tri=params.scale_trils[states]).sample(seed=key)


def select_states(config: GaussianHMMConfig, params: GaussianParams, num_states: int) -> GaussianParams:
    """The parameters of the first ``num_states`` state slots (means (K, D), scale_trils (K, D, D))."""
    del config
    return GaussianParams(params.means[:num_states], params.scale_trils[:num_states])


FAMILY = EmissionFamily(init_params, log_prob, init_optimizer, m_step, sample, select_states)
