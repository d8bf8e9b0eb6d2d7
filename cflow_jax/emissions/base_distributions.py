"""The flows' base distributions, as distrax distributions: N(0, I) and a per-state mixture.

The plain base is the standard normal (``distrax.MultivariateNormalDiag``). The mixture
base (``config.base_components = M > 1``) gives every state k a mixture of M diagonal
Gaussians in the flow-output space z (``distrax.MixtureSameFamily`` of a
``distrax.Categorical`` and a ``distrax.MultivariateNormalDiag``), so that one state can
put its mass on disjoint clusters. Every ``MixtureParams`` leaf has a leading K axis, so
sweeps slice it like the other state axes.

The distributions are distrax objects (``standard_normal``, ``mixture_distribution``) and
sampling goes through them. Their log-densities inside EM (``standard_normal_log_prob``,
``mixture_log_prob``, evaluated at every gradient step of every M-step) are the hand-written
formulas: distrax measured 5-8 % slower there (``benchmarks/bench_distrax.py``; figures in
the README), and a test checks that both give the same values. distrax is imported inside
the functions that use it: ``import cflow_jax`` and the core API stay light.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct

from cflow_jax.emissions._distrax import distrax as load_distrax
from cflow_jax.emissions.affine import softplus_inverse
from cflow_jax.emissions.kmeans import weighted_kmeans

Array = jax.Array

LOG_2PI = math.log(2 * math.pi)


def standard_normal(dim: int, dtype):
    """N(0, I_dim) as a distrax distribution (event shape (dim,))."""
    distrax = load_distrax()

    return distrax.MultivariateNormalDiag(jnp.zeros(dim, dtype), jnp.ones(dim, dtype))


def standard_normal_log_prob(z: Array) -> Array:
    """log N(z; 0, I) over the last axis, ``standard_normal(D).log_prob`` written out. (..., D) -> (...)."""
    return -0.5 * jnp.sum(z * z, axis=-1) - 0.5 * z.shape[-1] * LOG_2PI


@struct.dataclass
class MixtureParams:
    """Per-state mixture base: sum_m softmax(logits_k)_m N(z; means_km, diag(sigma_km^2)).

    logits: (K, M); means: (K, M, D); log_scales: (K, M, D) unconstrained, the component std
    is sigma = exp(floor + softplus(log_scales - floor)) with floor = log(min_scale) (a smooth
    lower bound that keeps a gradient, like the affine layer's cap).
    """

    logits: Array
    means: Array
    log_scales: Array


def mixture_log_scales(config: CFlowHMMConfig, mixture: MixtureParams) -> Array:
    """log sigma (K, M, D) of the mixture components, with the smooth floor log(min_scale)."""
    floor = math.log(config.min_scale)
    return floor + jax.nn.softplus(mixture.log_scales - floor)


def mixture_distribution(config, mixture: MixtureParams, c: Array):
    """The mixture base of the states coded by c (..., K) (one-hot): a distrax.MixtureSameFamily with
    batch shape (...) and event shape (D,)."""
    distrax = load_distrax()

    logits = jnp.tensordot(c, mixture.logits, 1)  # (..., M)
    means = jnp.tensordot(c, mixture.means, 1)  # (..., M, D)
    scales = jnp.exp(jnp.tensordot(c, mixture_log_scales(config, mixture), 1))  # (..., M, D)
    return distrax.MixtureSameFamily(distrax.Categorical(logits=logits), distrax.MultivariateNormalDiag(means, scales))


def mixture_log_prob(config, mixture: MixtureParams, z: Array, c: Array) -> Array:
    """log sum_m w_km N(z; mu_km, sigma_km^2) for base points z (..., D) and one-hot codes c (..., K) -> (...):
    ``mixture_distribution(config, mixture, c).log_prob(z)`` written out."""
    log_w = jnp.tensordot(c, jax.nn.log_softmax(mixture.logits, axis=-1), 1)  # (..., M)
    means = jnp.tensordot(c, mixture.means, 1)  # (..., M, D)
    log_s = jnp.tensordot(c, mixture_log_scales(config, mixture), 1)  # (..., M, D)
    u = (z[..., None, :] - means) * jnp.exp(-log_s)
    comp = -0.5 * jnp.sum(u * u, axis=-1) - jnp.sum(log_s, axis=-1) - 0.5 * z.shape[-1] * LOG_2PI
    return jax.scipy.special.logsumexp(log_w + comp, axis=-1)


def sample_mixture(config, mixture: MixtureParams, key, states: Array, dim: int, dtype) -> Array:
    """One base point per entry of states (N,) int: a component m ~ Categorical(w_k), then
    z ~ N(mu_km, diag(sigma_km^2)). -> (N, D)."""
    distrax = load_distrax()

    k_z, k_comp = jax.random.split(key)
    comp = distrax.Categorical(logits=mixture.logits[states]).sample(seed=k_comp)  # (N,)
    sigma = jnp.exp(mixture_log_scales(config, mixture))[states, comp]  # (N, D)
    return distrax.MultivariateNormalDiag(mixture.means[states, comp].astype(dtype), sigma.astype(dtype)).sample(seed=k_z)


def init_mixture(config: CFlowHMMConfig, key, z: Array, weights: Array) -> MixtureParams:
    """Mixture base started from weighted k-means of each state's base points.

    z: (N, K, D) every keyframe pushed through every state's starting flow; weights: (N, K).
    Means: the k-means centres; log-scales: the per-component weighted std (floored at 0.1,
    at most 1); logits: log of the component weight shares (+ a small floor).
    """
    m = config.base_components
    n, k, d = z.shape
    # Hard responsibilities so that k-means sees only the state's own keyframes (soft ones,
    # e.g. from k-means init, are one-hot anyway).
    w = weights * (weights >= 0.5 * jnp.max(weights, axis=1, keepdims=True))

    def one_state(key, zk, wk):
        offsets = jnp.linspace(-1.0, 1.0, m, dtype=zk.dtype)[:, None] * jnp.ones((1, d), zk.dtype)
        centers, onehot = weighted_kmeans(key, zk, wk, m, iters=15, fallback=offsets)
        cw = onehot * wk[:, None]  # (N, M)
        counts = cw.sum(0)
        var = jnp.einsum("nm,nmd->md", cw, (zk[:, None] - centers[None]) ** 2) / jnp.maximum(counts, 1e-12)[:, None]
        std = jnp.clip(jnp.sqrt(jnp.where(counts[:, None] > 1e-8, var, 1.0)), 0.1, 1.0)
        share = counts / jnp.maximum(counts.sum(), 1e-12)
        logits = jnp.log(jnp.where(counts.sum() > 1e-8, share, 1.0 / m) + 0.05)
        floor = math.log(config.min_scale)
        raw = floor + softplus_inverse(jnp.log(std) - floor)
        return MixtureParams(logits=logits, means=centers, log_scales=raw)

    keys = jax.vmap(lambda j: jax.random.fold_in(key, j))(jnp.arange(k))  # per state: independent of K
    return jax.vmap(one_state, in_axes=(0, 1, 1))(keys, z, w)
