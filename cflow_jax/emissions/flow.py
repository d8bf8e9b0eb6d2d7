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
  * ``cflow_jax.fitting.flow_start.from_gaussian_hmm(config, gaussian_model, key)`` builds a C-FlowHMM whose initial,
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
optimiser state is carried across EM iterations (em/loop.py threads it).

Finiteness: every coupling log-scale is bounded (scale_bound), the affine layer's scale
has a floor (``min_scale``: the smallest std it can express, like a covariance floor),
input noise keeps states whose keyframes coincide from collapsing, and a gradient step
that would produce a non-finite parameter is skipped.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from flax import struct
from jax import lax
from jax.scipy.linalg import solve_triangular

from cflow_jax.emissions import coupling, flow_training
from cflow_jax.emissions.affine import AffineParams, affine_from_gaussian, closed_form_affine, precision_factors
from cflow_jax.emissions.base import EmissionFamily
from cflow_jax.emissions.base_distributions import (
    MixtureParams,
    init_mixture,
    mixture_log_prob,
    mixture_log_scales,
    sample_mixture,
    standard_normal,
    standard_normal_log_prob,
)
from cflow_jax.emissions.coupling import CouplingParams
from cflow_jax.emissions.flow_capacity import FlowCapacity, capacity_from_config
from cflow_jax.emissions.flow_config import BASES, CFlowHMMConfig
from cflow_jax.emissions.gaussian import GaussianParams, weighted_moments

Array = jax.Array

__all__ = ["BASES", "AffineParams", "CFlowHMMConfig", "CFlowParams", "MixtureParams", "affine_from_gaussian", "precision_factors", "mixture_log_scales"]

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


def base_log_prob(config: CFlowHMMConfig, params: CFlowParams, z: Array, c: Array) -> Array:
    """log p_base(z | k): N(0, I), or the state's mixture when params.mixture is set."""
    if params.mixture is None:
        return standard_normal_log_prob(z)
    return mixture_log_prob(config, params.mixture, z, c)


def _state_log_prob(config: CFlowHMMConfig, params: CFlowParams, x: Array, c: Array) -> Array:
    z, log_det = state_inverse(config, params, x, c)
    return base_log_prob(config, params, z, c) + log_det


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
    return flow_training.flat_mask(
        CFlowParams(
            couplings=jax.tree_util.tree_map(lambda a: jnp.ones(a.shape, bool), params.couplings),
            affine=jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, bool), params.affine),
            mixture=jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, bool), params.mixture),
        )
    )


def _optimizer(config: CFlowHMMConfig, trainable: CFlowParams, weight_decay=None):
    return flow_training.optimizer(config, decay_mask=_decay_mask(trainable), weight_decay=weight_decay)


def init_optimizer(config: CFlowHMMConfig, params: CFlowParams):
    trainable = params.replace(capacity=None)
    return flow_training.init_optimizer(_optimizer(config, trainable), trainable)


def m_step(config: CFlowHMMConfig, params: CFlowParams, opt_state, x: Array, weights: Array, keys):
    """m_step_steps AdamW steps on the posterior-weighted log-likelihood. x (N, D), weights (N, K),
    keys (N, ...) one PRNG key per point (its input noise).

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
        return flow_training.gradient_steps(config, tx, loss, trainable, opt_state, x, keys, input_noise=capacity.input_noise)

    if trainable.affine is None:
        new, opt_new = gradient(None)
    else:
        # lax.cond skips the gradient steps of a Gaussian member (under vmap both branches run).
        closed = lambda _: (trainable.replace(affine=closed_form_affine(config, trainable.affine, x, weights)), opt_state)
        new, opt_new = lax.cond(capacity.gate == 0, closed, gradient, None)
    return new.replace(capacity=params.capacity), opt_new


def sample(config: CFlowHMMConfig, params: CFlowParams, key, states: Array) -> Array:
    """One draw of x | s for each of states (N,) int -> (N, D): a base draw (N(0, I), or for a
    mixture base a component and then z from it), then the forward flow."""
    dtype = params.couplings.w_out.dtype
    if params.mixture is None:
        z = standard_normal(params.dim, dtype).sample(seed=key, sample_shape=(states.shape[0],))
    else:
        z = sample_mixture(config, params.mixture, key, states, params.dim, dtype)
    codes = jax.nn.one_hot(states, config.num_states, dtype=z.dtype)
    return jax.vmap(lambda zi, c: state_forward(config, params, zi, c))(z, codes)


def select_states(config: CFlowHMMConfig, params: CFlowParams, num_states: int) -> CFlowParams:
    """The parameters of the first ``num_states`` of config.num_states state slots: the couplings'
    code rows (c_in (L, K, H)), the affine layer and the mixture base (leading K axes)."""
    keep = lambda tree: jax.tree_util.tree_map(lambda a: a[:num_states], tree)
    couplings = params.couplings._replace(c_in=params.couplings.c_in[..., :num_states, :])
    return params.replace(couplings=couplings, affine=keep(params.affine), mixture=keep(params.mixture))


FAMILY = EmissionFamily(init_params, log_prob, init_optimizer, m_step, sample, select_states)
