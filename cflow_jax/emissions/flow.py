"""C-FlowHMM emissions: ONE RealNVP flow conditioned on the hidden state (thesis chapter 5).

log p(x | s = k) = log N(g(x, k); 0, I) + log|det dg/dx|, with g (x -> z) a stack of L
affine coupling layers (``coupling.py``) whose conditioners see the state code
c = one_hot(k, K) concatenated to their input (K = config.num_states, i.e. K_max in a
sweep, so padded models share shapes; inactive states are masked by the HMM).

Base (``config.base``):
  "gaussian_init" (default): before the couplings, a state-conditioned affine layer
      z_0 = P_k (x - mu_k), P_k lower triangular (P_k = L_k^{-1} for the Cholesky factor
      L_k of a Gaussian covariance). With the couplings at the identity this IS a
      full-covariance Gaussian HMM emission, so the flow starts where the Gaussian HMM is
      and learns only the non-Gaussian part. The affine layer and the couplings are
      trained jointly in the M-step.
  "standard": the thesis' plain standard-normal base (every state starts as N(0, I) on
      the standardised data; only the transitions tell the states apart at first).

Mixture base (``config.base_components = M > 1``, thesis 5.9's limitation and a fix beyond
the thesis): after the flow, each state's base is a learned mixture of M diagonal
Gaussians in the flow-output space z instead of N(0, I),
    log p(x | k) = logsumexp_m [log w_km + log N(g(x, k); mu_km, diag(sigma_km^2))] + log|det dg/dx|,
so one state can put its mass on disjoint clusters (the flow alone is a diffeomorphism
of a connected, unimodal base and always leaves a bridge of mass between them). The
mixture (``MixtureParams``: (K, M) logits, (K, M, D) means and log-scales, every leaf
with a leading K axis so sweeps slice it like the other state axes) is trained by
gradient in the same M-step as the flow; ``init_params`` starts its means at a weighted
k-means (k-means++ seeding) of each state's keyframes pushed through the starting flow,
so the components start apart. M = 1 (default) is the plain base: no mixture leaves, the
model is exactly the previous one.

Where a fit starts:
  * ``init_params`` sees only flattened keyframes and initial responsibilities, so it
    sets the affine layer to the closed-form Gaussian moments of those responsibilities
    (the same floor and prior as ``GaussianHMMConfig``): ``cj.fit(CFlowHMMConfig(...))``
    starts exactly at the Gaussian HMM's *initial* model and then trains the flow by EM.
  * ``cflow_jax.flow_start.from_gaussian_hmm(config, gaussian_model, key)`` builds a C-FlowHMM whose initial,
    transition, end probabilities, standardisation and affine layer are those of a
    FITTED Gaussian HMM, couplings at the identity: its log-likelihood equals the
    Gaussian HMM's. ``cj.fit(config, demos, key, init_model=...)`` then continues EM,
    and ``fit_from_gaussian`` does both fits in one call ("start where the Gaussian HMM
    ends").

M-step: ``m_step_steps`` AdamW steps (global-norm clipping, decay of the coupling
networks only) on the weighted objective
    - sum_n sum_k w_nk log p(x_n + noise | k) / sum_nk w_nk,
which is (1/R) sum_r sum_t sum_k gamma_t^r(k) log p(x_t^r | k) up to the constant
(total keyframes / R), so the step size does not depend on the amount of data. The
optimiser state is carried across EM iterations (em.py threads it).

Finiteness: every coupling log-scale is bounded (scale_bound), the affine layer's scale
has a floor (``min_scale``: the smallest std it can express, like a covariance floor),
input noise keeps states whose keyframes coincide from collapsing, and a gradient step
that would produce a non-finite parameter is skipped.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
from flax import struct
from jax import lax
from jax.scipy.linalg import solve_triangular

from cflow_jax.emissions import coupling
from cflow_jax.emissions.base import EmissionFamily
from cflow_jax.emissions.coupling import CouplingParams, FlowTrainingConfig
from cflow_jax.emissions.flow_capacity import FlowCapacity, capacity_from_config
from cflow_jax.emissions.gaussian import GaussianParams, weighted_moments

Array = jax.Array

BASES = ("gaussian_init", "standard")


@dataclasses.dataclass(frozen=True)
class CFlowHMMConfig(FlowTrainingConfig):
    """C-FlowHMM. Flow, training and EM settings: see ``FlowTrainingConfig``.

    base: "gaussian_init" (a state-conditioned affine layer started from the Gaussian
        moments, default) or "standard" (standard-normal base only, as in the thesis).
    base_components: M, Gaussians in each state's base distribution (1: the unimodal base
        above; M > 1: a learned mixture of M diagonal Gaussians per state in the flow-output
        space, after the affine layer if there is one, so that one state can cover
        disjoint clusters). Its component stds have the floor min_scale.
    min_covar, covariance_prior: floor and identity prior of the Gaussian moments that
        start the affine layer (as in GaussianHMMConfig).
    min_scale: the smallest std (standardised units) the affine layer can express; must
        be below sqrt(min_covar) so that every Gaussian start is representable exactly.
    Capacity (flow_gate, capacity, capacity_levels, capacity_folds): see
    ``FlowTrainingConfig``; here flow_gate = 0 holds the couplings at the identity and fits
    the affine layer in closed form, i.e. exactly a Gaussian HMM (needs base="gaussian_init");
    with base="standard" levels whose gate is below 1 are not searched.
    """

    base: str = "gaussian_init"
    base_components: int = 1
    min_covar: float = 1e-3
    covariance_prior: float = 1.0
    min_scale: float = 1e-2

    def __post_init__(self):
        super().__post_init__()
        if self.base not in BASES:
            raise ValueError(f"base must be one of {BASES}; got {self.base!r}")
        if not isinstance(self.base_components, int) or isinstance(self.base_components, bool) or self.base_components < 1:
            raise ValueError(f"base_components must be an integer >= 1; got {self.base_components!r}")
        if self.min_covar < 0 or self.covariance_prior < 0:
            raise ValueError("min_covar and covariance_prior must be >= 0")
        if not self.min_scale > 0 or (self.min_covar > 0 and self.min_scale >= math.sqrt(self.min_covar)):
            raise ValueError(f"min_scale must lie in (0, sqrt(min_covar)); got {self.min_scale}")
        if self.base == "standard" and self.flow_gate < 1.0:
            raise ValueError("flow_gate below 1 needs base='gaussian_init' (the standard base has no affine layer to fall back to)")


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


@struct.dataclass
class CFlowParams:
    """couplings: CouplingParams (leading layer axis, code size K); affine: AffineParams or None;
    mixture: MixtureParams (base_components > 1) or None (the unimodal base);
    capacity: FlowCapacity (scalar leaves, not trained) or None (the config's values)."""

    couplings: CouplingParams
    affine: AffineParams | None = None
    mixture: MixtureParams | None = None
    capacity: FlowCapacity | None = None

    @property
    def dim(self) -> int:
        return int(self.couplings.w_in.shape[-2] + self.couplings.b_out.shape[-1] // 2)


def _softplus_inverse(y: Array) -> Array:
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
    return AffineParams(means=means, tril=jnp.tril(prec, -1), log_diag=cap - _softplus_inverse(cap - target))


def _bound_and_gate(config: CFlowHMMConfig, params: CFlowParams):
    cap = params.capacity
    return (config.scale_bound, config.flow_gate) if cap is None else (cap.scale_bound, cap.gate)


def state_inverse(config: CFlowHMMConfig, params: CFlowParams, x: Array, c: Array) -> tuple[Array, Array]:
    """g: x -> z for one sample x (D,) and state code c (K,). Returns (z (D,), log|det dz/dx| ()).

    Leading axes broadcast (x (N, 1, D) with c = eye(K) evaluates every state)."""
    log_det = jnp.zeros((), x.dtype)
    if params.affine is not None:
        prec, log_diag = precision_factors(config, params.affine)
        x = jnp.einsum("...de,...e->...d", jnp.tensordot(c, prec, 1), x - c @ params.affine.means)
        log_det = c @ jnp.sum(log_diag, axis=-1)
    bound, gate = _bound_and_gate(config, params)
    z, ld = coupling.inverse(params.couplings, x, c, bound, config.activation, gate)
    return z, ld + log_det


def state_forward(config: CFlowHMMConfig, params: CFlowParams, z: Array, c: Array) -> Array:
    """f = g^-1: z -> x (the generative direction) for one base point z (D,) and code c (K,)."""
    bound, gate = _bound_and_gate(config, params)
    x, _ = coupling.forward(params.couplings, z, c, bound, config.activation, gate)
    if params.affine is not None:
        prec, _ = precision_factors(config, params.affine)
        x = c @ params.affine.means + solve_triangular(jnp.tensordot(c, prec, 1), x, lower=True)
    return x


def mixture_log_scales(config: CFlowHMMConfig, mixture: MixtureParams) -> Array:
    """log sigma (K, M, D) of the mixture components, with the smooth floor log(min_scale)."""
    floor = math.log(config.min_scale)
    return floor + jax.nn.softplus(mixture.log_scales - floor)


def mixture_log_prob(config: CFlowHMMConfig, mixture: MixtureParams, z: Array, c: Array) -> Array:
    """log sum_m w_km N(z; mu_km, sigma_km^2) for base points z (..., D) and codes c (..., K) -> (...)."""
    log_w = jnp.tensordot(c, jax.nn.log_softmax(mixture.logits, axis=-1), 1)  # (..., M)
    means = jnp.tensordot(c, mixture.means, 1)  # (..., M, D)
    log_s = jnp.tensordot(c, mixture_log_scales(config, mixture), 1)  # (..., M, D)
    u = (z[..., None, :] - means) * jnp.exp(-log_s)
    comp = -0.5 * jnp.sum(u * u, axis=-1) - jnp.sum(log_s, axis=-1) - 0.5 * z.shape[-1] * coupling.LOG_2PI
    return jax.scipy.special.logsumexp(log_w + comp, axis=-1)


def base_log_prob(config: CFlowHMMConfig, params: CFlowParams, z: Array, c: Array) -> Array:
    """log p_base(z | k): N(0, I), or the state's mixture when params.mixture is set."""
    if params.mixture is None:
        return coupling.standard_normal_log_prob(z)
    return mixture_log_prob(config, params.mixture, z, c)


def _state_log_prob(config: CFlowHMMConfig, params: CFlowParams, x: Array, c: Array) -> Array:
    z, log_det = state_inverse(config, params, x, c)
    return base_log_prob(config, params, z, c) + log_det


def _weighted_kmeans(key, points: Array, weights: Array, num_components: int, iters: int = 15) -> tuple[Array, Array]:
    """Weighted k-means with k-means++ seeding on points (N, D), weights (N,) >= 0.

    Returns (centres (M, D), assignment one-hot (N, M)). Without weight the centres fall back
    to fixed offsets (-1..1 along every axis), so they are always finite and distinct.
    """
    n, d = points.shape
    m = num_components
    offsets = jnp.linspace(-1.0, 1.0, m, dtype=points.dtype)[:, None] * jnp.ones((1, d), points.dtype)
    has_weight = jnp.sum(weights) > 1e-8
    keys = jax.random.split(key, m)

    def add_center(centers, i):
        d2 = jnp.sum((points[:, None] - centers[None]) ** 2, -1) + jnp.where(jnp.arange(m) < i, 0.0, jnp.inf)[None]
        d2 = jnp.min(d2, axis=1)
        d2 = jnp.where(jnp.isfinite(d2), d2, 1.0)  # the first centre: weights alone
        score = weights * d2
        ok = jnp.sum(score) > 1e-12
        logits = jnp.where(score > 0, jnp.log(jnp.where(score > 0, score, 1.0)), -jnp.inf)
        choice = jax.random.categorical(keys[i], jnp.where(ok, logits, 0.0))
        return centers.at[i].set(jnp.where(ok & has_weight, points[choice], offsets[i])), None

    centers, _ = lax.scan(add_center, offsets, jnp.arange(m))

    def assign(centers):
        return jax.nn.one_hot(jnp.argmin(jnp.sum((points[:, None] - centers[None]) ** 2, -1), axis=1), m, dtype=points.dtype)

    def lloyd(centers, _):
        w = assign(centers) * weights[:, None]
        counts = w.sum(0)
        new = (w.T @ points) / jnp.maximum(counts, 1e-12)[:, None]
        return jnp.where(counts[:, None] > 1e-8, new, centers), None

    centers, _ = lax.scan(lloyd, centers, None, length=iters)
    return centers, assign(centers)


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
        centers, onehot = _weighted_kmeans(key, zk, wk, m)
        cw = onehot * wk[:, None]  # (N, M)
        counts = cw.sum(0)
        var = jnp.einsum("nm,nmd->md", cw, (zk[:, None] - centers[None]) ** 2) / jnp.maximum(counts, 1e-12)[:, None]
        std = jnp.clip(jnp.sqrt(jnp.where(counts[:, None] > 1e-8, var, 1.0)), 0.1, 1.0)
        share = counts / jnp.maximum(counts.sum(), 1e-12)
        logits = jnp.log(jnp.where(counts.sum() > 1e-8, share, 1.0 / m) + 0.05)
        floor = math.log(config.min_scale)
        raw = floor + _softplus_inverse(jnp.log(std) - floor)
        return MixtureParams(logits=logits, means=centers, log_scales=raw)

    keys = jax.vmap(lambda j: jax.random.fold_in(key, j))(jnp.arange(k))  # per state: independent of K
    return jax.vmap(one_state, in_axes=(0, 1, 1))(keys, z, w)


@functools.partial(jax.jit, static_argnums=0)
def init_params(config: CFlowHMMConfig, key, x: Array, weights: Array) -> CFlowParams:
    """Identity couplings; for base="gaussian_init" the affine layer is the Gaussian of the weighted moments."""
    k, d = weights.shape[1], x.shape[1]
    if config.base_components > 1:
        # Split off the mixture's key: base_components = 1 draws exactly the couplings it always did.
        key, k_mix = jax.random.split(key)
    couplings = coupling.init_couplings(key, d, k, config.num_layers, config.hidden_width, config.hidden_layers, x.dtype)
    capacity = capacity_from_config(config, x.dtype)
    if config.base == "standard":
        params = CFlowParams(couplings=couplings, capacity=capacity)
    else:
        start = GaussianParams(jnp.zeros((k, d), x.dtype), jnp.broadcast_to(jnp.eye(d, dtype=x.dtype), (k, d, d)))
        g = weighted_moments(x, weights, config.min_covar, config.covariance_prior, start)
        params = CFlowParams(couplings=couplings, affine=affine_from_gaussian(config, g.means, g.scale_trils), capacity=capacity)
    if config.base_components > 1:
        z, _ = state_inverse(config, params, x[:, None, :], jnp.eye(k, dtype=x.dtype))  # (N, K, D)
        params = params.replace(mixture=init_mixture(config, k_mix, z, weights))
    return params


def log_prob(config: CFlowHMMConfig, params: CFlowParams, x: Array) -> Array:
    """log p(x | s = k) for all K states at once. (..., D) -> (..., K)."""
    batch_shape, dim = x.shape[:-1], x.shape[-1]
    points = x.reshape(-1, dim)
    codes = jnp.eye(config.num_states, dtype=x.dtype)
    # Broadcast (N, 1, D) against the K codes: one batched program for all states.
    out = _state_log_prob(config, params, points[:, None, :], codes)  # (N, K)
    return out.reshape(*batch_shape, config.num_states)


def _decay_mask(params: CFlowParams) -> Array:
    """Weight decay on the coupling networks (toward the identity flow), not on the affine layer or the mixture base.

    params: the trainable parameters (capacity None)."""
    return coupling.flat_mask(
        CFlowParams(
            couplings=jax.tree_util.tree_map(lambda a: jnp.ones(a.shape, bool), params.couplings),
            affine=jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, bool), params.affine),
            mixture=jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, bool), params.mixture),
        )
    )


def _optimizer(config: CFlowHMMConfig, trainable: CFlowParams, weight_decay=None):
    return coupling.optimizer(config, decay_mask=_decay_mask(trainable), weight_decay=weight_decay)


def init_optimizer(config: CFlowHMMConfig, params: CFlowParams):
    trainable = params.replace(capacity=None)
    return coupling.init_optimizer(_optimizer(config, trainable), trainable)


def _closed_form_affine(config: CFlowHMMConfig, affine: AffineParams, x: Array, weights: Array) -> AffineParams:
    """The Gaussian M-step written into the affine layer (weighted moments, floor and prior)."""
    prec, _ = precision_factors(config, affine)
    eye = jnp.broadcast_to(jnp.eye(x.shape[-1], dtype=x.dtype), prec.shape)
    previous = GaussianParams(affine.means, jax.vmap(lambda p, e: solve_triangular(p, e, lower=True))(prec, eye))
    g = weighted_moments(x, weights, config.min_covar, config.covariance_prior, previous)
    return affine_from_gaussian(config, g.means, g.scale_trils)


def m_step(config: CFlowHMMConfig, params: CFlowParams, opt_state, x: Array, weights: Array, key):
    """m_step_steps AdamW steps on the posterior-weighted log-likelihood. x (N, D), weights (N, K).

    The capacity (``params.capacity``) sets the input noise and the decay and is not trained.
    With gate 0 the couplings are the identity, so instead the affine layer takes the
    closed-form Gaussian M-step and nothing else changes (a Gaussian HMM's EM step).
    """
    capacity = params.capacity if params.capacity is not None else capacity_from_config(config, x.dtype)
    trainable = params.replace(capacity=None)
    total = jnp.maximum(jnp.sum(weights), 1e-12)

    def loss(p, xb):
        lp = log_prob(config, p.replace(capacity=capacity), xb)
        return -jnp.sum(jnp.where(weights > 0, weights * lp, 0.0)) / total

    tx = _optimizer(config, trainable, capacity.weight_decay)

    def gradient(_):
        return coupling.gradient_steps(config, tx, loss, trainable, opt_state, x, key, input_noise=capacity.input_noise)

    if trainable.affine is None:
        new, opt_new = gradient(None)
    else:
        # lax.cond skips the gradient steps of a Gaussian member (under vmap both branches run).
        closed = lambda _: (trainable.replace(affine=_closed_form_affine(config, trainable.affine, x, weights)), opt_state)
        new, opt_new = lax.cond(capacity.gate == 0, closed, gradient, None)
    return new.replace(capacity=params.capacity), opt_new


def sample(config: CFlowHMMConfig, params: CFlowParams, key, states: Array) -> Array:
    """One draw of x | s for each of states (N,) int -> (N, D): base draw (for a mixture base:
    a component, then z from it), then the forward flow."""
    k_z, k_comp = jax.random.split(key) if params.mixture is not None else (key, None)
    z = jax.random.normal(k_z, (states.shape[0], params.dim), params.couplings.w_out.dtype)
    codes = jax.nn.one_hot(states, config.num_states, dtype=z.dtype)
    if params.mixture is not None:
        mix = params.mixture
        comp = jax.random.categorical(k_comp, mix.logits[states])  # (N,)
        sigma = jnp.exp(mixture_log_scales(config, mix))[states, comp]  # (N, D)
        z = mix.means[states, comp] + sigma * z
    return jax.vmap(lambda zi, c: state_forward(config, params, zi, c))(z, codes)


FAMILY = EmissionFamily(init_params, log_prob, init_optimizer, m_step, sample)
