"""The C-FlowHMM's state-conditioned affine layer z = P_k (x - mu_k), before the couplings.

P_k is lower triangular with a smooth std floor (``min_scale``) on its diagonal; with
P_k = L_k^{-1} for the Cholesky factor L_k of a Gaussian covariance, the layer (couplings
at the identity) IS a full-covariance Gaussian emission, which is how a flow starts from
the Gaussian moments (``affine_from_gaussian``) and how a gate-0 member takes the
closed-form Gaussian M-step (``closed_form_affine``).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct
from jax.scipy.linalg import solve_triangular

from cflow_jax.emissions.flow_config import CFlowHMMConfig
from cflow_jax.emissions.gaussian import GaussianParams, weighted_moments

Array = jax.Array


@struct.dataclass
class AffineParams:
    """State-conditioned affine layer z = P_k (x - mu_k).

    means: (K, D) mu_k; tril: (K, D, D), only the strictly lower part is used;
    log_diag: (K, D) unconstrained; the diagonal of P_k is exp(cap - softplus(cap - log_diag))
    with cap = -log(min_scale), a smooth upper bound (std floor) that keeps a gradient.
    """

    means: Array
    tril: Array
    log_diag: Array


def softplus_inverse(y: Array) -> Array:
    """x with softplus(x) = y (y floored at 1e-6; the identity above 20). Elementwise."""
    y = jnp.maximum(y, 1e-6)
    return jnp.where(y > 20.0, y, jnp.log(jnp.expm1(jnp.minimum(y, 20.0))))


def precision_factors(config: CFlowHMMConfig, affine: AffineParams) -> tuple[Array, Array]:
    """(P (K, D, D) lower triangular, log diag(P) (K, D)) of the affine layer."""
    cap = -math.log(config.min_scale)
    log_diag = cap - jax.nn.softplus(cap - affine.log_diag)
    eye = jnp.eye(affine.means.shape[-1], dtype=affine.means.dtype)
    return jnp.tril(affine.tril, -1) + eye * jnp.exp(log_diag)[..., None, :], log_diag


def affine_from_gaussian(config: CFlowHMMConfig, means: Array, scale_trils: Array) -> AffineParams:
    """The affine layer equal to N(mu_k, L_k L_k^T): P_k = L_k^{-1}. Shapes (K, D), (K, D, D)."""
    dim = means.shape[-1]
    eye = jnp.broadcast_to(jnp.eye(dim, dtype=means.dtype), scale_trils.shape)
    prec = jax.vmap(lambda l, e: solve_triangular(l, e, lower=True))(scale_trils, eye)
    cap = -math.log(config.min_scale)
    target = jnp.minimum(-jnp.log(jnp.diagonal(scale_trils, axis1=-2, axis2=-1)), cap - 1e-3)
    return AffineParams(means=means, tril=jnp.tril(prec, -1), log_diag=cap - softplus_inverse(cap - target))


def closed_form_affine(config: CFlowHMMConfig, affine: AffineParams, x: Array, weights: Array) -> AffineParams:
    """The Gaussian M-step written into the affine layer (weighted moments, floor and prior)."""
    prec, _ = precision_factors(config, affine)
    eye = jnp.broadcast_to(jnp.eye(x.shape[-1], dtype=x.dtype), prec.shape)
    previous = GaussianParams(affine.means, jax.vmap(lambda p, e: solve_triangular(p, e, lower=True))(prec, eye))
    g = weighted_moments(x, weights, config.min_covar, config.covariance_prior, previous)
    return affine_from_gaussian(config, g.means, g.scale_trils)
