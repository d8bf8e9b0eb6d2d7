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
codes c = eye(K) evaluates every state at once as plain batched matmuls
(concat(x_kept, c) @ W = x_kept @ W_x + c @ W_c). The layers run in a ``lax.scan`` (one
compiled layer body, which roughly halves compilation time against an unrolled loop); in
``inverse`` x is broadcast against the codes first, so the first layer is in the scan too
(a C-FlowHMM fit's program compiled 9 % faster than with the first layer, whose x-only
product the states could share, outside it; the same results).

What the two flow families share beyond the layers (training settings, optimiser,
gradient steps) is in ``flow_training``; their base distributions in ``base_distributions``.
"""

from __future__ import annotations

import itertools
import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax


Array = jax.Array

ACTIVATIONS: dict[str, Callable] = {"tanh": jnp.tanh, "relu": jax.nn.relu, "elu": jax.nn.elu, "gelu": jax.nn.gelu}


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
    leading axes broadcast: x (N, 1, D) with codes c (K, K) gives (N, K, D), (N, K). scale_bound and gate
    (the factor on every layer's (s, t), see ``FlowCapacity``) may be traced scalars."""
    act = ACTIVATIONS[activation]
    num_layers = params.num_layers
    kept_size = params.w_in.shape[-2]
    shape = jnp.broadcast_shapes(x.shape[:-1], c.shape[:-1])
    if num_layers == 0:
        return x, jnp.zeros(shape, x.dtype)
    y = jnp.broadcast_to(x, shape + x.shape[-1:])
    y, log_dets = lax.scan(lambda y, p: _inverse_layer(p, y, c, kept_size, scale_bound, act, gate), y, params)
    return (jnp.flip(y, -1) if num_layers % 2 else y), jnp.sum(log_dets, axis=0)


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
