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

Each component first applies its own diagonal affine map z_0 = (x - shift_km) * p_km
(p_km > 0 per dimension, with the std floor ``min_scale``), then its couplings; like the
C-FlowHMM's Gaussian-initialised affine layer, this map is trained but neither bounded by
``scale_bound`` nor decayed, so GenHMM stands on the same footing as the C-FlowHMM.

Initialisation (``init_params``): component m of state k starts as a diagonal Gaussian in
its affine map: the state's weighted variance (with one identity pseudo-observation and a
floor, not clipped) and a mean halfway between the state's weighted mean and a keyframe
drawn from the state's responsibilities (for M = 1: the weighted mean). The draw breaks
the symmetry between components, which would otherwise receive identical gradients
forever. The couplings start at the identity (zero output layers), as in the C-FlowHMM.

Capacity (``flow_capacity``): ``params.capacity`` holds the input noise, scale bound,
coupling gate and decay as traced values; gate 0 makes every component its diagonal
Gaussian (a diagonal Gaussian-mixture HMM, trained by the same gradient steps), and
``capacity="auto"`` chooses among levels on held-out demonstrations as for the C-FlowHMM
(not the default for GenHMM: see the note on ``GenHMMConfig.capacity``).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import ClassVar

import jax
import jax.numpy as jnp
from flax import struct

from cflow_jax.emissions import coupling, flow_training
from cflow_jax.emissions.base import EmissionFamily
from cflow_jax.emissions.base_distributions import standard_normal, standard_normal_log_prob
from cflow_jax.emissions.coupling import CouplingParams
from cflow_jax.emissions.flow_training import FlowTrainingConfig
from cflow_jax.emissions.flow_capacity import FlowCapacity, capacity_from_config

Array = jax.Array

_VARIANCE_FLOOR = 1e-3
_VARIANCE_PRIOR = 1.0


@dataclasses.dataclass(frozen=True)
class GenHMMConfig(FlowTrainingConfig):
    """GenHMM. Flow, training and EM settings (the same regularisation defaults as the
    C-FlowHMM): see ``FlowTrainingConfig``.

    num_components: M flows per state (the thesis uses 2 and 5).
    init_scale: start each component at its state's diagonal std (True) or unit std.
    min_scale: the smallest std (standardised units) a component's affine map can express.
    capacity: "fixed" by default (the config's own input noise, scale bound and decay);
        "auto" chooses it on held-out demonstrations as for the C-FlowHMM.
    """

    TRAINING_FIELDS: ClassVar[tuple] = FlowTrainingConfig.TRAINING_FIELDS + ("init_scale",)

    num_components: int = 2
    init_scale: bool = True
    min_scale: float = 1e-2
    # The capacity search's compiled member program for GenHMM crashed XLA's CPU compiler
    # (a segmentation fault, twice in four test-suite runs): GenHMM fits its own level by default.
    capacity: str = "fixed"

    def __post_init__(self):
        super().__post_init__()
        if not isinstance(self.num_components, int) or self.num_components < 1:
            raise ValueError(f"num_components must be an integer >= 1; got {self.num_components!r}")
        if not self.min_scale > 0:
            raise ValueError(f"min_scale must be > 0; got {self.min_scale}")


@struct.dataclass
class GenHMMParams:
    """flows: CouplingParams with leading (K, M) axes; log_weights: (K, M) log w_km;
    shifts: (K, M, D) and log_precisions: (K, M, D) unconstrained, each component's affine map
    (None: the identity); capacity: FlowCapacity (not trained) or None (the config's values)."""

    flows: CouplingParams
    log_weights: Array
    shifts: Array | None = None
    log_precisions: Array | None = None
    capacity: FlowCapacity | None = None

    @property
    def dim(self) -> int:
        return int(self.flows.w_in.shape[-2] + self.flows.b_out.shape[-1] // 2)


def _no_code(dtype) -> Array:
    return jnp.zeros((0,), dtype)


def _bound_and_gate(config: GenHMMConfig, params: GenHMMParams):
    cap = params.capacity
    return (config.scale_bound, 1.0) if cap is None else (cap.scale_bound, cap.gate)


def _log_precision(config: GenHMMConfig, raw: Array) -> Array:
    """log p = cap - softplus(cap - raw) with cap = -log(min_scale): a smooth std floor."""
    cap = -math.log(config.min_scale)
    return cap - jax.nn.softplus(cap - raw)


def _raw_log_precision(config: GenHMMConfig, log_precision: Array) -> Array:
    cap = -math.log(config.min_scale)
    y = jnp.maximum(cap - jnp.minimum(log_precision, cap - 1e-3), 1e-6)
    return cap - jnp.where(y > 20.0, y, jnp.log(jnp.expm1(jnp.minimum(y, 20.0))))


def component_log_probs(config: GenHMMConfig, params: GenHMMParams, x: Array) -> Array:
    """log p_km(x_n) for every component. x (N, D) -> (N, K, M)."""
    code = _no_code(x.dtype)
    bound, gate = _bound_and_gate(config, params)
    k, m = params.log_weights.shape
    d = x.shape[-1]
    shifts = jnp.zeros((k, m, d), x.dtype) if params.shifts is None else params.shifts
    log_prec = jnp.zeros((k, m, d), x.dtype) if params.log_precisions is None else _log_precision(config, params.log_precisions)

    def one_flow(p, shift, lp):  # all N points at once (the coupling functions broadcast leading axes)
        z, log_det = coupling.inverse(p, (x - shift) * jnp.exp(lp), code, bound, config.activation, gate)
        return standard_normal_log_prob(z) + log_det + jnp.sum(lp)  # (N,)

    out = jax.vmap(jax.vmap(one_flow))(params.flows, shifts, log_prec)  # (K, M, N)
    return jnp.moveaxis(out, -1, 0)


def make_flows(config: GenHMMConfig, key, dim: int, num_states: int, dtype=None) -> CouplingParams:
    """K*M identity coupling stacks (leading (K, M) axes)."""
    k, m = num_states, config.num_components
    # State j's flows come from fold_in(key, j): a model padded to K_max states starts like one with K.
    flows = jax.vmap(
        lambda j: coupling.init_couplings(
            jax.random.fold_in(key, j), dim, 0, config.num_layers, config.hidden_width, config.hidden_layers, dtype, batch_shape=(m,)
        )
    )(jnp.arange(k))
    return flows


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
        pick = lambda j, lg: jax.random.categorical(jax.random.fold_in(k_pick, j), lg[None, :], axis=-1, shape=(m,))
        picks = jax.vmap(pick)(jnp.arange(k), logits)  # (K, M)
        shifts = 0.5 * (means[:, None, :] + x[picks])
    else:
        shifts = means[:, None, :]
    log_prec = jnp.broadcast_to(-0.5 * jnp.log(var)[:, None, :], (k, m, d)) if config.init_scale else jnp.zeros((k, m, d), x.dtype)
    return GenHMMParams(
        flows=make_flows(config, k_flow, d, k, x.dtype),
        log_weights=jnp.full((k, m), -jnp.log(m), x.dtype),
        shifts=shifts,
        log_precisions=_raw_log_precision(config, log_prec),
        capacity=capacity_from_config(config, x.dtype),
    )


def log_prob(config: GenHMMConfig, params: GenHMMParams, x: Array) -> Array:
    """log sum_m w_km p_km(x) for all states. (..., D) -> (..., K)."""
    batch_shape, dim = x.shape[:-1], x.shape[-1]
    comp = component_log_probs(config, params, x.reshape(-1, dim))
    out = jax.nn.logsumexp(comp + params.log_weights, axis=-1)
    return out.reshape(*batch_shape, params.log_weights.shape[0])


def _trainable(params: GenHMMParams) -> GenHMMParams:
    """What the gradient steps update: flows and affine maps (weights are closed form, capacity fixed)."""
    return params.replace(log_weights=jnp.zeros((0,), params.log_weights.dtype), capacity=None)


def _optimizer(config: GenHMMConfig, trainable: GenHMMParams, weight_decay=None):
    mask = trainable.replace(
        flows=jax.tree_util.tree_map(lambda a: jnp.ones(a.shape, bool), trainable.flows),
        log_weights=jnp.zeros((0,), bool),
        shifts=jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, bool), trainable.shifts),
        log_precisions=jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, bool), trainable.log_precisions),
    )
    return flow_training.optimizer(config, decay_mask=flow_training.flat_mask(mask), weight_decay=weight_decay)


def init_optimizer(config: GenHMMConfig, params: GenHMMParams):
    trainable = _trainable(params)
    return flow_training.init_optimizer(_optimizer(config, trainable), trainable)


def m_step(config: GenHMMConfig, params: GenHMMParams, opt_state, x: Array, weights: Array, keys):
    """Closed-form mixture weights, then gradient steps on the flows. x (N, D), weights (N, K),
    keys (N, ...) one PRNG key per point (its input noise)."""
    comp = component_log_probs(config, params, x)  # (N, K, M)
    resp = jax.lax.stop_gradient(weights[..., None] * jax.nn.softmax(comp + params.log_weights, axis=-1))
    m = config.num_components
    c = config.pseudo_count
    state_counts = jnp.sum(weights, axis=0)  # (K,)
    new_weights = (jnp.sum(resp, axis=0) + c) / (state_counts[:, None] + m * c)
    log_weights = jnp.where(state_counts[:, None] > 1e-8, jnp.log(jnp.maximum(new_weights, 1e-30)), params.log_weights)
    log_weights = log_weights - jax.nn.logsumexp(log_weights, axis=-1, keepdims=True)
    total = jnp.maximum(jnp.sum(resp), 1e-12)
    capacity = params.capacity if params.capacity is not None else capacity_from_config(config, x.dtype)
    trainable = _trainable(params)

    def loss(p, xb):
        lp = component_log_probs(config, p.replace(log_weights=params.log_weights, capacity=capacity), xb)
        return -jnp.sum(jnp.where(resp > 0, resp * lp, 0.0)) / total

    tx = _optimizer(config, trainable, capacity.weight_decay)
    new, opt_state = flow_training.gradient_steps(config, tx, loss, trainable, opt_state, x, keys, input_noise=capacity.input_noise)
    return new.replace(log_weights=log_weights, capacity=params.capacity), opt_state


def sample(config: GenHMMConfig, params: GenHMMParams, key, states: Array) -> Array:
    """One draw of x | s per entry of states (N,) int: a component, then its flow. -> (N, D)."""
    k_comp, k_z = jax.random.split(key)
    n = states.shape[0]
    comps = jax.random.categorical(k_comp, params.log_weights[states], axis=-1)  # (N,)
    z = standard_normal(params.dim, params.log_weights.dtype).sample(seed=k_z, sample_shape=(n,))
    code = _no_code(z.dtype)
    bound, gate = _bound_and_gate(config, params)
    y = jax.vmap(jax.vmap(lambda p: coupling.forward(p, z, code, bound, config.activation, gate)[0]))(params.flows)  # (K, M, N, D)
    y = y[states, comps, jnp.arange(n)]
    if params.shifts is None:
        return y
    log_prec = _log_precision(config, params.log_precisions)[states, comps]
    return params.shifts[states, comps] + y * jnp.exp(-log_prec)


def select_states(config: GenHMMConfig, params: GenHMMParams, num_states: int) -> GenHMMParams:
    """The parameters of the first ``num_states`` state slots: every trained leaf has a leading K axis."""
    keep = lambda tree: jax.tree_util.tree_map(lambda a: a[:num_states], tree)
    return params.replace(flows=keep(params.flows), log_weights=params.log_weights[:num_states], shifts=keep(params.shifts), log_precisions=keep(params.log_precisions))


FAMILY = EmissionFamily(init_params, log_prob, init_optimizer, m_step, sample, select_states)
