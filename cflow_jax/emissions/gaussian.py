"""Gaussian emissions: log p(x | s = k) = N(x; mu_k, L_k L_k^T), with a covariance type.

Parameters (a pytree, the same for every type): means (K, D) and scale_trils (K, D, D),
the lower Cholesky factors of the covariances. ``covariance_type`` (static, a config
field) constrains them as hmmlearn's types do, in the standardised units the model works in:
"full" any, "diag" diagonal, "spherical" a multiple of the identity per state, "tied" one
full covariance shared by every state (stored K times). log_prob reads only what the type
lets vary: O(KD) per keyframe for diag and spherical, one triangular inverse for tied.

The M-step is closed form. The prior of each type is hmmlearn's M-step with
``covars_prior = c`` and ``covars_weight = c + 1`` (diag, spherical), or ``covars_prior = c I``
and ``covars_weight = c + D`` (full, tied), ``means_weight = 0``, where c = ``covariance_prior``
is a number of pseudo-observations of an identity covariance (the data are standardised, so
the identity is the data's own scale):
  full       C_k = (S_k + c I) / (n_k + c)                  S_k the weighted scatter about mu_k
  diag       C_k = diag((diag S_k + c) / (n_k + c))         the diagonal of full's estimate
  spherical  C_k = mean_d((diag S_k + c) / (n_k + c)) I     the mean of diag's variances
  tied       C   = (sum_k S_k + c I) / (sum_k n_k + c)      the prior counted once, not per state
then ``min_covar`` is added to every variance (the diagonal). Both keep every state
positive-definite on tiny data, where hmmlearn stops with "covars must be symmetric,
positive-definite".
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.scipy.linalg import solve_triangular

from cflow_jax.emissions._distrax import distrax as load_distrax
from cflow_jax.emissions.base import EmissionFamily, HMMConfig

Array = jax.Array


COVARIANCE_TYPES = ("full", "diag", "spherical", "tied")


def check_covariance_type(covariance_type) -> str:
    if covariance_type not in COVARIANCE_TYPES:
        raise ValueError(f"covariance_type must be one of {', '.join(map(repr, COVARIANCE_TYPES))}; got {covariance_type!r}")
    return covariance_type


_COVARIANCE_SHAPES = {
    "full": (lambda k, d: (k, d, d), "(K, D, D): one covariance matrix per state"),
    "diag": (lambda k, d: (k, d), "(K, D): each state's variances"),
    "spherical": (lambda k, d: (k,), "(K,): one variance per state"),
    "tied": (lambda k, d: (d, d), "(D, D): the covariance every state shares"),
}


def full_covariances(covariances, covariance_type: str, num_states: int, dim: int) -> np.ndarray:
    """hmmlearn's ``covars_`` of a type as K full matrices (K, D, D), float64: full (K, D, D),
    diag (K, D) variances, spherical (K,) variances, tied (D, D)."""
    check_covariance_type(covariance_type)
    shape_of, what = _COVARIANCE_SHAPES[covariance_type]
    covariances = np.asarray(covariances, dtype=np.float64)
    want = shape_of(num_states, dim)
    if covariances.shape != want:
        raise ValueError(f"covariances for covariance_type={covariance_type!r} must have shape {want}, {what}; got {covariances.shape}")
    if covariance_type in ("diag", "spherical"):
        if not np.all(covariances > 0):
            raise ValueError(f"covariances for covariance_type={covariance_type!r} are variances and must be > 0")
        return np.broadcast_to(covariances.reshape(num_states, -1), (num_states, dim))[:, :, None] * np.eye(dim)
    if covariance_type == "tied":
        return np.broadcast_to(covariances, (num_states, dim, dim)).copy()
    return covariances


@dataclasses.dataclass(frozen=True)
class GaussianHMMConfig(HMMConfig):
    """Gaussian HMM. See HMMConfig for the EM settings.

    covariance_type: "full" (default), "diag", "spherical" or "tied" (module docstring).
    min_covar: floor added to each variance, the covariance's diagonal (standardised units).
    covariance_prior: pseudo-observations of an identity covariance (0 = maximum likelihood).
    """

    TRAINING_FIELDS: ClassVar[tuple] = HMMConfig.TRAINING_FIELDS + ("min_covar", "covariance_prior")

    min_covar: float = 1e-3
    covariance_prior: float = 1.0
    covariance_type: str = "full"

    def __post_init__(self):
        super().__post_init__()
        if self.min_covar < 0 or self.covariance_prior < 0:
            raise ValueError("min_covar and covariance_prior must be >= 0")
        check_covariance_type(self.covariance_type)


@struct.dataclass
class GaussianParams:
    """means: (K, D); scale_trils: (K, D, D) lower Cholesky factors of the covariances."""

    means: Array
    scale_trils: Array

    @property
    def covariances(self) -> Array:
        return self.scale_trils @ jnp.swapaxes(self.scale_trils, -1, -2)


def gaussian_log_prob(means: Array, scale_trils: Array, x: Array, covariance_type: str = "full") -> Array:
    """log N(x; mu_k, L_k L_k^T) for all k. Shapes: (K, D), (K, D, D), (..., D) -> (..., K).

    "full": |L_k^{-1} (x - mu_k)|^2 with the K small triangular inverses formed once: one
    (N, D) @ (D, D) product per state (a loop over states, not a batched triangular solve,
    which XLA runs ~20x slower on CPU). Subtracting the mean before the product keeps the
    result as accurate as the solve (no expansion of the square). "diag" and "spherical"
    read only the diagonals of the L_k; "tied" only L_0 (every state holds the same).
    """
    batch_shape = x.shape[:-1]
    dim = x.shape[-1]
    dtype = jnp.result_type(means, scale_trils, x)
    points = x.reshape(-1, dim).astype(dtype)
    means = means.astype(dtype)
    scale_trils = scale_trils.astype(dtype)
    if covariance_type in ("diag", "spherical"):
        sd = jnp.diagonal(scale_trils, axis1=-2, axis2=-1)  # (K, D)
        y = (points[:, None, :] - means[None]) / sd[None]
        maha = jnp.sum(y * y, axis=-1)  # (N, K)
    elif covariance_type == "tied":
        inv_tril = solve_triangular(scale_trils[0], jnp.eye(dim, dtype=dtype), lower=True)
        y = points @ inv_tril.T
        diff = y[:, None, :] - (means @ inv_tril.T)[None]
        maha = jnp.sum(diff * diff, axis=-1)
    else:
        eye = jnp.broadcast_to(jnp.eye(dim, dtype=dtype), scale_trils.shape)
        inv_trils = solve_triangular(scale_trils, eye, lower=True)  # (K, D, D) L_k^{-1}

        def one_state(args):
            mean, inv_tril = args
            y = (points - mean) @ inv_tril.T  # (N, D)
            return jnp.sum(y * y, axis=-1)

        maha = jax.lax.map(one_state, (means, inv_trils)).T  # (N, K)
    half_log_det = jnp.sum(jnp.log(jnp.diagonal(scale_trils, axis1=-2, axis2=-1)), axis=-1)
    out = -0.5 * maha - half_log_det - 0.5 * dim * math.log(2 * math.pi)
    return out.reshape(*batch_shape, means.shape[0])


def _structured_trils(x: Array, weights: Array, means: Array, counts: Array, min_covar: float, prior: float, covariance_type: str) -> Array:
    """The M-step's Cholesky factors (K, D, D) of each type (module docstring's formulas)."""
    k, dim = means.shape
    eye = jnp.eye(dim, dtype=x.dtype)
    diff = x[:, None, :] - means[None, :, :]  # (N, K, D)
    if covariance_type in ("diag", "spherical"):
        scatter = jnp.einsum("nk,nkd->kd", weights, diff * diff)
        var = (scatter + prior) / (counts + prior)[:, None] if prior > 0 else scatter / jnp.maximum(counts, 1e-12)[:, None]
        if covariance_type == "spherical":
            var = jnp.broadcast_to(jnp.mean(var, axis=1, keepdims=True), var.shape)
        return jnp.sqrt(var + min_covar)[:, :, None] * eye
    if covariance_type == "tied":
        scatter = jnp.einsum("nk,nkd,nke->de", weights, diff, diff)
        total = jnp.sum(counts)
        cov = (scatter + prior * eye) / (total + prior) if prior > 0 else scatter / jnp.maximum(total, 1e-12)
        tril = jnp.linalg.cholesky(0.5 * (cov + cov.T) + min_covar * eye)
        return jnp.broadcast_to(tril, (k, dim, dim))
    scatter = jnp.einsum("nk,nkd,nke->kde", weights, diff, diff)
    cov = (scatter + prior * eye) / (counts + prior)[:, None, None] if prior > 0 else scatter / jnp.maximum(counts, 1e-12)[:, None, None]
    return jnp.linalg.cholesky(0.5 * (cov + jnp.swapaxes(cov, -1, -2)) + min_covar * eye)


def weighted_moments(
    x: Array, weights: Array, min_covar: float, prior: float, previous: GaussianParams, covariance_type: str = "full"
) -> GaussianParams:
    """Closed-form weighted mean and covariance per state. Shapes: (N, D), (N, K) -> params (K, ...).

    A state that no keyframe reaches keeps its previous mean; its previous covariance too,
    except under "tied", where every state takes the shared one."""
    counts = jnp.sum(weights, axis=0)  # (K,)
    means = (weights.T @ x) / jnp.maximum(counts, 1e-12)[:, None]
    trils = _structured_trils(x, weights, means, counts, min_covar, prior, covariance_type)
    reached = counts > 1e-8
    if covariance_type == "tied":
        reached = jnp.broadcast_to(jnp.any(reached), reached.shape)
    diagonals = jnp.diagonal(trils, axis1=-2, axis2=-1)
    valid = reached & jnp.all(jnp.isfinite(trils), axis=(1, 2)) & jnp.all(diagonals > 0, axis=1)
    means = jnp.where((counts > 1e-8)[:, None], means, previous.means)
    trils = jnp.where(valid[:, None, None], trils, previous.scale_trils)
    return GaussianParams(means=means, scale_trils=trils)


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def _init_moments(min_covar: float, prior: float, covariance_type: str, x: Array, weights: Array) -> GaussianParams:
    k, d = weights.shape[1], x.shape[1]
    start = GaussianParams(jnp.zeros((k, d), x.dtype), jnp.broadcast_to(jnp.eye(d, dtype=x.dtype), (k, d, d)))
    return weighted_moments(x, weights, min_covar, prior, start, covariance_type)


def init_params(config: GaussianHMMConfig, key, x: Array, weights: Array) -> GaussianParams:
    # One compiled program: called outside jit (as em.initial_model does), op-by-op
    # dispatch of the moments and the Cholesky costs ~0.6 s of compilation per fit.
    del key
    return _init_moments(float(config.min_covar), float(config.covariance_prior), config.covariance_type, x, weights)


def log_prob(config: GaussianHMMConfig, params: GaussianParams, x: Array) -> Array:
    return gaussian_log_prob(params.means, params.scale_trils, x, config.covariance_type)


def init_optimizer(config, params):
    return ()


def m_step(config: GaussianHMMConfig, params: GaussianParams, opt_state, x: Array, weights: Array, keys):
    del keys
    return weighted_moments(x, weights, config.min_covar, config.covariance_prior, params, config.covariance_type), opt_state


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
