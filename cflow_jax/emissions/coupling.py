"""RealNVP affine coupling layers, conditioned on a vector, as pure functions on a pytree.

One layer, in the normalising direction x -> z (the thesis' g = f^-1, eq. 5.12):

    z_kept  = x_kept
    z_other = x_other * exp(s) + t,    (s_raw, t) = MLP(concat(x_kept, c)),  s = b tanh(s_raw)

c is a conditioning vector (the one-hot hidden state for the C-FlowHMM, empty for the
unconditional flows of GenHMM); it is not masked. log|det dz/dx| of the layer is sum(s).
The log-scale is bounded by b = ``scale_bound`` so that no layer can shrink or stretch a
direction by more than e^b: on a state whose keyframes all coincide (the last state of
the LASA demos) the density stays finite.

Masks: ``x_kept`` is the first floor(D/2) entries and ``x_other`` the rest; after every
layer the vector is reversed, so consecutive layers alternate (layer 0 keeps the first
floor(D/2) dimensions, layer 1 the last floor(D/2), ...). Every layer transforms
ceil(D/2) >= 1 dimensions, so odd D works, and for D = 1 the kept part is empty: the
conditioner then sees only c and the layer is a c-dependent affine map.

The last linear map of every conditioner starts at zero, so a fresh flow is the identity.

Parameters of L layers are stacked along a leading axis (``CouplingParams``); extra
leading axes (one flow per state and component in GenHMM) are handled by ``jax.vmap``.
``inverse`` and ``forward`` are written for ONE sample x (D,) and one code c (C,) (lift
them with vmap), and their leading axes also broadcast: x (N, 1, D) with the K one-hot
codes c = eye(K) evaluates every state at once as plain batched matmuls, and the x-only
part of the first layer is computed once and shared by all states:
concat(x_kept, c) @ W = x_kept @ W_x + c @ W_c. Layers 2..L run in a ``lax.scan`` (one
compiled layer body, which roughly halves compilation time against an unrolled loop).

This module also holds what the two flow families share: the training settings
(``FlowTrainingConfig``), the optimiser and the scan of weighted gradient steps.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax
from jax import lax
from jax.flatten_util import ravel_pytree

from cflow_jax.emissions.base import HMMConfig
from cflow_jax.emissions.flow_capacity import DEFAULT_LEVELS, check_levels

Array = jax.Array

ACTIVATIONS: dict[str, Callable] = {"tanh": jnp.tanh, "relu": jax.nn.relu, "elu": jax.nn.elu, "gelu": jax.nn.gelu}
LOG_2PI = math.log(2 * math.pi)


class CouplingParams(NamedTuple):
    """L coupling layers; every array has a leading layer axis L.

    D = data dimension, C = code size, H = hidden width, J = hidden layers,
    d_k = floor(D/2) kept, d_o = D - d_k transformed.

    w_in: (L, d_k, H), c_in: (L, C, H), b_in: (L, H)   first conditioner layer
    w_hid: (L, J-1, H, H), b_hid: (L, J-1, H)          further hidden layers
    w_out: (L, H, 2 d_o), b_out: (L, 2 d_o)            output [s_raw, t]; zero at init
    """

    w_in: Array
    c_in: Array
    b_in: Array
    w_hid: Array
    b_hid: Array
    w_out: Array
    b_out: Array

    @property
    def num_layers(self) -> int:
        return int(self.w_in.shape[-3])


def split_sizes(dim: int) -> tuple[int, int]:
    """(d_k, d_o): how many dimensions a layer keeps and transforms."""
    kept = dim // 2
    return kept, dim - kept


def init_couplings(key, dim: int, cond_dim: int, num_layers: int, hidden_width: int, hidden_layers: int, dtype=None, batch_shape=()) -> CouplingParams:
    """Identity coupling stack: LeCun-normal hidden weights, zero output layers.

    batch_shape: extra leading axes (independent flows, e.g. (K, M) for GenHMM).
    The weights of code entry j (c_in[..., j, :]) are drawn from fold_in(key, j), and the
    fan-in counts a one-hot code as one input, so the first K code rows do not depend on
    the code size: a model padded to K_max states starts like one with K states.
    """
    if hidden_layers < 1:
        raise ValueError(f"hidden_layers must be >= 1; got {hidden_layers}")
    dtype = dtype or jnp.zeros(()).dtype
    kept, other = split_sizes(dim)
    h, L, b = hidden_width, num_layers, tuple(batch_shape)
    shapes = [b + (L, kept, h), b + (L, hidden_layers - 1, h, h)]
    fan_in = 1.0 / math.sqrt(max(kept + min(cond_dim, 1), 1))
    scales = [fan_in, 1.0 / math.sqrt(h)]
    sizes = [math.prod(s) for s in shapes]
    # One draw for the x-side weights: each random-number kernel costs compile time.
    flat = jax.random.normal(key, (sum(sizes),), dtype)
    pieces = jnp.split(flat, list(itertools.accumulate(sizes))[:-1])
    w_in, w_hid = (p.reshape(s) * c for p, s, c in zip(pieces, shapes, scales))
    k_code = jax.random.fold_in(key, 1_000_003)
    rows = jax.vmap(lambda j: jax.random.normal(jax.random.fold_in(k_code, j), b + (L, h), dtype))(jnp.arange(cond_dim))
    c_in = jnp.moveaxis(rows, 0, -2) * fan_in  # (cond_dim, *b, L, H) -> (*b, L, cond_dim, H)
    return CouplingParams(
        w_in=w_in,
        c_in=c_in,
        b_in=jnp.zeros(b + (L, h), dtype),
        w_hid=w_hid,
        b_hid=jnp.zeros(b + (L, hidden_layers - 1, h), dtype),
        w_out=jnp.zeros(b + (L, h, 2 * other), dtype),
        b_out=jnp.zeros(b + (L, 2 * other), dtype),
    )


def _layer(params: CouplingParams, l: int) -> CouplingParams:
    return CouplingParams(*(a[l] for a in params))


def _log_scale_shift(p: CouplingParams, kept: Array, c: Array, scale_bound, activation: Callable, gate=1.0):
    """(s, t) of one layer: shapes (..., d_o) each, broadcasting kept (..., d_k) against c (..., C).

    scale_bound and gate may be traced scalars; gate multiplies (s, t), so gate = 0 is the
    identity layer whatever the weights."""
    h = activation(kept @ p.w_in + c @ p.c_in + p.b_in)
    for j in range(p.w_hid.shape[0]):
        h = activation(h @ p.w_hid[j] + p.b_hid[j])
    out = h @ p.w_out + p.b_out
    d_o = out.shape[-1] // 2
    return gate * scale_bound * jnp.tanh(out[..., :d_o]), gate * out[..., d_o:]


def _inverse_layer(p, y, c, kept_size, scale_bound, act, gate):
    s, t = _log_scale_shift(p, y[..., :kept_size], c, scale_bound, act, gate)
    y = jnp.concatenate([jnp.broadcast_to(y[..., :kept_size], s.shape[:-1] + (kept_size,)), y[..., kept_size:] * jnp.exp(s) + t], axis=-1)
    return jnp.flip(y, -1), jnp.sum(s, axis=-1)


def inverse(params: CouplingParams, x: Array, c: Array, scale_bound=1.0, activation: str = "tanh", gate=1.0) -> tuple[Array, Array]:
    """x -> z. Written for one sample, x: (D,), c: (C,) -> (z (D,), log|det dz/dx| ()), but
    leading axes broadcast: x (N, 1, D) with codes c (K, K) gives (N, K, D), (N, K), and the
    first layer's x-only product is then computed once for all codes. scale_bound and gate
    (the factor on every layer's (s, t), see ``FlowCapacity``) may be traced scalars."""
    act = ACTIVATIONS[activation]
    num_layers = params.num_layers
    kept_size = params.w_in.shape[-2]
    if num_layers == 0:
        return x, jnp.zeros(jnp.broadcast_shapes(x.shape[:-1], c.shape[:-1]), x.dtype)
    # The first layer outside the scan: its output takes the broadcast shape of x and c.
    y, log_det = _inverse_layer(_layer(params, 0), x, c, kept_size, scale_bound, act, gate)
    if num_layers > 1:
        rest = CouplingParams(*(a[1:] for a in params))
        y, log_dets = lax.scan(lambda y, p: _inverse_layer(p, y, c, kept_size, scale_bound, act, gate), y, rest)
        log_det = log_det + jnp.sum(log_dets, axis=0)
    return (jnp.flip(y, -1) if num_layers % 2 else y), log_det


def forward(params: CouplingParams, z: Array, c: Array, scale_bound=1.0, activation: str = "tanh", gate=1.0) -> tuple[Array, Array]:
    """z -> x (the generative direction); shapes as in ``inverse``. Returns (x, log|det dx/dz|)."""
    act = ACTIVATIONS[activation]
    num_layers = params.num_layers
    kept_size = params.w_in.shape[-2]
    z = jnp.broadcast_to(z, jnp.broadcast_shapes(z.shape[:-1], c.shape[:-1]) + z.shape[-1:])
    if num_layers == 0:
        return z, jnp.zeros(z.shape[:-1], z.dtype)

    def layer(y, p):
        y = jnp.flip(y, -1)
        s, t = _log_scale_shift(p, y[..., :kept_size], c, scale_bound, act, gate)
        return jnp.concatenate([y[..., :kept_size], (y[..., kept_size:] - t) * jnp.exp(-s)], axis=-1), -jnp.sum(s, axis=-1)

    y, log_dets = lax.scan(layer, jnp.flip(z, -1) if num_layers % 2 else z, params, reverse=True)
    return y, jnp.sum(log_dets, axis=0)


def standard_normal_log_prob(z: Array) -> Array:
    """log N(z; 0, I) over the last axis."""
    return -0.5 * jnp.sum(z * z, axis=-1) - 0.5 * z.shape[-1] * LOG_2PI


# ----------------------------------------------------------------------------------------
# Training settings and the gradient M-step shared by the flow families.


@dataclasses.dataclass(frozen=True)
class FlowTrainingConfig(HMMConfig):
    """Flow architecture, gradient M-step and EM settings shared by C-FlowHMM and GenHMM.

    Defaults are for the thesis regime (5 to 40 demonstrations of 3 to 9 keyframes, a few
    PCA dimensions), on standardised data.

    num_layers: L coupling layers (4).
    hidden_width: units per conditioner hidden layer (32: few demos, small networks).
    hidden_layers: hidden layers per conditioner (2).
    activation: "tanh" (smooth densities), "relu", "elu" or "gelu".
    scale_bound: |log-scale| of every coupling layer is at most this (1.0).
    learning_rate: Adam step size at the start (5e-3).
    lr_half_life: the step size halves every this many EM iterations (20), down to
        lr_floor * learning_rate (0.05); 0 keeps it constant. The M-step is stochastic
        (input noise), so a decaying step lets the log-likelihood settle and the
        convergence criterion fire.
    m_step_steps: optax steps per EM iteration (20); the optimiser state is carried over
        EM iterations.
    grad_clip: global gradient-norm clip (10).
    weight_decay: decoupled (AdamW) decay of the coupling networks toward the identity
        flow (1e-2): the few-demo regulariser; the Gaussian affine layer is not decayed.
    input_noise: std of Gaussian noise added to the standardised keyframes at every
        gradient step (0.1; 0 turns it off). It keeps states whose keyframes coincide
        from collapsing and smooths the density between the few demonstrations.
    flow_gate: factor on every coupling layer's (s, t) (``flow_capacity``): 1 the flow, 0
        the couplings held at the identity (the family's Gaussian end).
    capacity: "auto" (default): ``cj.fit`` chooses (flow_gate, input_noise, scale_bound,
        weight_decay) among ``capacity_levels`` by the held-out log-likelihood of whole
        demonstrations (``cflow_jax.capacity``), then refits the chosen level on all demos;
        "fixed": use this config's own values.
    capacity_levels: the candidate levels, tuples (gate, input_noise, scale_bound,
        weight_decay); default ``flow_capacity.DEFAULT_LEVELS``, from the Gaussian end to a
        sharp flow.
    capacity_folds: at most this many folds over the demonstrations (leave-one-demo-out
        when there are fewer demos).
    EM (overrides HMMConfig): max_iters=100, tol=0.05 nats per demo per iteration,
        window=5, patience=3: the change is averaged over 5 iterations and must stay
        below tol 3 times in a row, which tolerates the noise of the M-step.
    """

    max_iters: int = 100
    tol: float = 0.05
    window: int = 5
    patience: int = 3
    num_layers: int = 4
    hidden_width: int = 32
    hidden_layers: int = 2
    activation: str = "tanh"
    scale_bound: float = 1.0
    learning_rate: float = 5e-3
    lr_half_life: float = 20.0
    lr_floor: float = 0.05
    m_step_steps: int = 20
    grad_clip: float = 10.0
    weight_decay: float = 1e-2
    input_noise: float = 0.1
    flow_gate: float = 1.0
    capacity: str = "auto"
    capacity_levels: tuple = DEFAULT_LEVELS
    capacity_folds: int = 5

    def __post_init__(self):
        super().__post_init__()
        if self.num_layers < 0:
            raise ValueError(f"num_layers must be >= 0; got {self.num_layers}")
        if self.hidden_width < 1 or self.hidden_layers < 1:
            raise ValueError("hidden_width and hidden_layers must be >= 1")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}; got {self.activation!r}")
        if not self.scale_bound > 0:
            raise ValueError(f"scale_bound must be > 0; got {self.scale_bound}")
        if not self.learning_rate > 0 or self.m_step_steps < 1:
            raise ValueError("learning_rate must be > 0 and m_step_steps >= 1")
        if not self.grad_clip > 0:
            raise ValueError(f"grad_clip must be > 0; got {self.grad_clip}")
        if self.lr_half_life < 0 or not 0 < self.lr_floor <= 1:
            raise ValueError("lr_half_life must be >= 0 and lr_floor in (0, 1]")
        if self.weight_decay < 0 or self.input_noise < 0:
            raise ValueError("weight_decay and input_noise must be >= 0")
        if not 0.0 <= self.flow_gate <= 1.0:
            raise ValueError(f"flow_gate must lie in [0, 1]; got {self.flow_gate}")
        if self.capacity not in ("auto", "fixed"):
            raise ValueError(f"capacity must be 'auto' or 'fixed'; got {self.capacity!r}")
        object.__setattr__(self, "capacity_levels", check_levels(self.capacity_levels))
        if not isinstance(self.capacity_folds, int) or isinstance(self.capacity_folds, bool) or self.capacity_folds < 2:
            raise ValueError(f"capacity_folds must be an integer >= 2; got {self.capacity_folds!r}")


def optimizer(config: FlowTrainingConfig, decay_mask: Array | None = None, weight_decay=None) -> optax.GradientTransformation:
    """Global-norm clipping, then AdamW, on a FLAT parameter vector (see ``gradient_steps``).

    decay_mask: (P,) 1.0 where weight decay applies (default everywhere). weight_decay: the
    decay factor, may be traced (default config.weight_decay). The same chain as
    ``optax.adamw`` (scale_by_adam, decoupled decay, step size); one vector instead of a
    pytree of small leaves keeps the optimiser at a handful of kernels per step.
    """
    lr = config.learning_rate
    if config.lr_half_life > 0:
        lr = optax.exponential_decay(
            init_value=lr,
            transition_steps=config.lr_half_life * config.m_step_steps,
            decay_rate=0.5,
            end_value=config.lr_floor * config.learning_rate,
        )
    wd = config.weight_decay if weight_decay is None else weight_decay

    def decay_update(updates, state, params):
        mask = 1.0 if decay_mask is None else decay_mask
        return updates + wd * mask * params, state

    decay = optax.GradientTransformation(lambda params: optax.EmptyState(), decay_update)
    return optax.chain(optax.clip_by_global_norm(config.grad_clip), optax.scale_by_adam(), decay, optax.scale_by_learning_rate(lr))


def flat_mask(mask_tree) -> Array:
    """A pytree of bool arrays shaped like the parameters -> the (P,) float vector in ``ravel_pytree`` order."""
    return ravel_pytree(jax.tree_util.tree_map(lambda m: jnp.asarray(m, jnp.float32), mask_tree))[0]


def init_optimizer(tx, params):
    return tx.init(ravel_pytree(params)[0])


def gradient_steps(config: FlowTrainingConfig, tx, loss_fn, params, opt_state, x: Array, key, input_noise=None):
    """config.m_step_steps optimiser steps on loss_fn(params, noisy_x); fresh input noise each step.

    input_noise: the noise std, may be traced (default config.input_noise).
    The optimiser works on the flattened parameters (``opt_state`` from ``init_optimizer``).
    A step whose result is not finite is skipped (parameters and optimiser state kept),
    so no data can turn a model into NaN.
    """
    flat, unravel = ravel_pytree(params)
    flat_loss = lambda v, xb: loss_fn(unravel(v), xb)

    def step(carry, k):
        v, s = carry
        if input_noise is None:
            xb = x + config.input_noise * jax.random.normal(k, x.shape, x.dtype) if config.input_noise > 0 else x
        else:
            xb = x + input_noise * jax.random.normal(k, x.shape, x.dtype)
        grads = jax.grad(flat_loss)(v, xb)
        updates, s_new = tx.update(grads, s, v)
        v_new = v + updates
        ok = jnp.all(jnp.isfinite(v_new))
        s_new = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), s_new, s)
        return (jnp.where(ok, v_new, v), s_new), None

    (flat, opt_state), _ = lax.scan(step, (flat, opt_state), jax.random.split(key, config.m_step_steps))
    return unravel(flat), opt_state
