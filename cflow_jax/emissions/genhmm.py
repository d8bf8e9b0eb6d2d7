"""GenHMM emissions (Liu et al. 2019, arXiv:1910.05744): a mixture of M unconditional
RealNVP flows per state,

    p(x | s = k) = sum_m w_km p_km(x),   p_km(x) = N(g_km(x); 0, I) |det dg_km/dx|.

The K*M flows share one architecture; their parameters are stacked along leading (K, M)
axes and evaluated with vmap (one batched program, no Python loop over flows).

M-step (generalised EM, all on the full data set):
  1. component responsibilities r_nkm = w_nk * softmax_m(log w_km + log p_km(x_n)) from
     the state posteriors w_nk and the current flows (constants to the gradient);
  2. mixture weights in closed form, w_km = (sum_n r_nkm + c) / (sum_n w_nk + M c)
     (c = config.pseudo_count; a state no keyframe reaches keeps its weights);
  3. m_step_steps AdamW steps on - sum_nkm r_nkm log p_km(x_n + noise) / sum_nkm r_nkm.
Two faults reported for the reference implementation (github.com/FirstHandScientist/genhmm)
are avoided here: the log-likelihood is NOT divided by the feature dimension (that would
change the weight of the emissions against the transitions in the E-step), and the
mixture-weight statistics are summed over ALL keyframes, not taken from the last
mini-batch of an epoch.

Initialisation (``init_params``): component m of state k starts as a diagonal Gaussian,
written into the coupling biases (``coupling.set_diagonal_affine``): the state's weighted
variance (with one identity pseudo-observation and a floor) and a mean halfway between
the state's weighted mean and a keyframe drawn from the state's responsibilities (for
M = 1: the weighted mean). The draw breaks the symmetry between components, which would
otherwise receive identical gradients forever. The networks' output weights start at
zero, as in the C-FlowHMM.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from flax import struct

from cflow_jax.emissions import coupling
from cflow_jax.emissions.base import EmissionFamily
from cflow_jax.emissions.coupling import CouplingParams, FlowTrainingConfig

Array = jax.Array

_VARIANCE_FLOOR = 1e-3
_VARIANCE_PRIOR = 1.0


@dataclasses.dataclass(frozen=True)
class GenHMMConfig(FlowTrainingConfig):
    """GenHMM. Flow, training and EM settings (the same regularisation defaults as the
    C-FlowHMM): see ``FlowTrainingConfig``.

    num_components: M flows per state (the thesis uses 2 and 5).
    init_scale: start each component at its state's diagonal std (True) or unit std.
    """

    num_components: int = 2
    init_scale: bool = True

    def __post_init__(self):
        super().__post_init__()
        if not isinstance(self.num_components, int) or self.num_components < 1:
            raise ValueError(f"num_components must be an integer >= 1; got {self.num_components!r}")


@struct.dataclass
class GenHMMParams:
    """flows: CouplingParams with leading (K, M) axes; log_weights: (K, M) log w_km."""

    flows: CouplingParams
    log_weights: Array

    @property
    def dim(self) -> int:
        return int(self.flows.w_in.shape[-2] + self.flows.b_out.shape[-1] // 2)


def _no_code(dtype) -> Array:
    return jnp.zeros((0,), dtype)


def component_log_probs(config: GenHMMConfig, flows: CouplingParams, x: Array) -> Array:
    """log p_km(x_n) for every flow. x (N, D) -> (N, K, M)."""
    code = _no_code(x.dtype)

    def one_flow(p):  # all N points at once (the coupling functions broadcast leading axes)
        z, log_det = coupling.inverse(p, x, code, config.scale_bound, config.activation)
        return coupling.standard_normal_log_prob(z) + log_det  # (N,)

    out = jax.vmap(jax.vmap(one_flow))(flows)  # (K, M, N)
    return jnp.moveaxis(out, -1, 0)


def make_flows(config: GenHMMConfig, key, dim: int, shifts: Array, log_scales: Array, dtype=None) -> CouplingParams:
    """K*M coupling stacks mapping z = (x - shift_km) exp(log_scale_km); shapes (K, M, D) each."""
    k, m = shifts.shape[:2]
    flows = coupling.init_couplings(key, dim, 0, config.num_layers, config.hidden_width, config.hidden_layers, dtype, batch_shape=(k, m))
    one = lambda p, shift, log_scale: coupling.set_diagonal_affine(p, shift, log_scale, config.scale_bound)
    return jax.vmap(jax.vmap(one))(flows, shifts, log_scales)


@functools.partial(jax.jit, static_argnums=0)
def init_params(config: GenHMMConfig, key, x: Array, weights: Array) -> GenHMMParams:
    k, m, d = weights.shape[1], config.num_components, x.shape[1]
    k_pick, k_flow = jax.random.split(key)
    counts = jnp.sum(weights, axis=0)  # (K,)
    reached = counts > 1e-8
    safe = jnp.maximum(counts, 1e-12)[:, None]
    means = (weights.T @ x) / safe
    var = (weights.T @ (x * x)) / safe - means**2
    var = (jnp.maximum(var, 0.0) * counts[:, None] + _VARIANCE_PRIOR) / (counts[:, None] + _VARIANCE_PRIOR) + _VARIANCE_FLOOR
    means = jnp.where(reached[:, None], means, 0.0)
    var = jnp.where(reached[:, None], var, 1.0)
    if m > 1:
        logits = jnp.where(weights > 0, jnp.log(jnp.where(weights > 0, weights, 1.0)), -jnp.inf).T  # (K, N)
        logits = jnp.where(reached[:, None], logits, 0.0)
        picks = jax.random.categorical(k_pick, logits[:, None, :], axis=-1, shape=(k, m))  # (K, M)
        shifts = 0.5 * (means[:, None, :] + x[picks])
    else:
        shifts = means[:, None, :]
    log_scales = jnp.broadcast_to(-0.5 * jnp.log(var)[:, None, :], (k, m, d)) if config.init_scale else jnp.zeros((k, m, d), x.dtype)
    flows = make_flows(config, k_flow, d, shifts, log_scales, x.dtype)
    return GenHMMParams(flows=flows, log_weights=jnp.full((k, m), -jnp.log(m), x.dtype))


def log_prob(config: GenHMMConfig, params: GenHMMParams, x: Array) -> Array:
    """log sum_m w_km p_km(x) for all states. (..., D) -> (..., K)."""
    batch_shape, dim = x.shape[:-1], x.shape[-1]
    comp = component_log_probs(config, params.flows, x.reshape(-1, dim))
    out = jax.nn.logsumexp(comp + params.log_weights, axis=-1)
    return out.reshape(*batch_shape, params.log_weights.shape[0])


def _optimizer(config: GenHMMConfig):
    return coupling.optimizer(config)


def init_optimizer(config: GenHMMConfig, params: GenHMMParams):
    return coupling.init_optimizer(_optimizer(config), params.flows)


def m_step(config: GenHMMConfig, params: GenHMMParams, opt_state, x: Array, weights: Array, key):
    """Closed-form mixture weights, then gradient steps on the flows. x (N, D), weights (N, K)."""
    comp = component_log_probs(config, params.flows, x)  # (N, K, M)
    resp = jax.lax.stop_gradient(weights[..., None] * jax.nn.softmax(comp + params.log_weights, axis=-1))
    m = config.num_components
    c = config.pseudo_count
    state_counts = jnp.sum(weights, axis=0)  # (K,)
    new_weights = (jnp.sum(resp, axis=0) + c) / (state_counts[:, None] + m * c)
    log_weights = jnp.where(state_counts[:, None] > 1e-8, jnp.log(jnp.maximum(new_weights, 1e-30)), params.log_weights)
    log_weights = log_weights - jax.nn.logsumexp(log_weights, axis=-1, keepdims=True)
    total = jnp.maximum(jnp.sum(resp), 1e-12)

    def loss(flows, xb):
        lp = component_log_probs(config, flows, xb)
        return -jnp.sum(jnp.where(resp > 0, resp * lp, 0.0)) / total

    flows, opt_state = coupling.gradient_steps(config, _optimizer(config), loss, params.flows, opt_state, x, key)
    return GenHMMParams(flows=flows, log_weights=log_weights), opt_state


def sample(config: GenHMMConfig, params: GenHMMParams, key, states: Array) -> Array:
    """One draw of x | s per entry of states (N,) int: a component, then its flow. -> (N, D)."""
    k_comp, k_z = jax.random.split(key)
    n = states.shape[0]
    comps = jax.random.categorical(k_comp, params.log_weights[states], axis=-1)  # (N,)
    z = jax.random.normal(k_z, (n, params.dim), params.log_weights.dtype)
    code = _no_code(z.dtype)

    def one_flow(p):
        return coupling.forward(p, z, code, config.scale_bound, config.activation)[0]

    every = jax.vmap(jax.vmap(one_flow))(params.flows)  # (K, M, N, D)
    return every[states, comps, jnp.arange(n)]


FAMILY = EmissionFamily(init_params, log_prob, init_optimizer, m_step, sample)
