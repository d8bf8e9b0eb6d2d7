"""Dynamic time warping against reference executions, one keyframe at a time.

The evidence a 1-nearest-neighbour with DTW uses, as monitoring columns: how far an execution
is, warped in time, from the nearest training success and from the nearest training failure.
A ``SequenceBank`` holds reference executions standardised by the training successes'
keyframes (per dimension mean and standard deviation; a constant dimension keeps scale 1).

DTW (the convention of tslearn's ``dtw``): the local cost of matching keyframes a_i and b_j is
their squared Euclidean distance; the accumulated cost A(i, j) = cost(i, j) + min(A(i-1, j),
A(i, j-1), A(i-1, j-1)), A(0, 0) = 0; the distance of whole sequences is sqrt(A(T_a, T_b)).
Keyframe by keyframe, the execution's t-th keyframe turns row t-1 of A against every reference
into row t (``bank_step``), so a stream costs one row per reference and keyframe, and the
distance of the prefix x_{1:t} to a whole reference is sqrt(A(t, T_b)): the prefix's verdict is
the one of the execution truncated there. Within a row, A(t, j) = c_j + min(a_j, A(t, j-1))
with a_j = min(A(t-1, j), A(t-1, j-1)): maps v -> min(p, q + v) compose associatively, so the row
is one associative scan (exact: only additions and minima).

Columns (names of ``monitor.feature_sets``), higher = more like a success:

    dtw_to_successes     -min_p DTW(x_{1:t}, success_p)
    dtw_to_failures      min_n DTW(x_{1:t}, failure_n)
    dtw_open_end         -min_p min_j sqrt(A_p(t, j)): the prefix against the best-matching
                         beginning of any success (open-ended alignment); never rises with t, so
                         an alarm on it latches
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from cflow_jax._utils.host_arrays import to_device
from cflow_jax.data.demos import Demos

Array = jax.Array

__all__ = ["SequenceBank", "bank_columns", "bank_start", "bank_step", "dtw_distances", "fit_bank", "pad_banks"]


@struct.dataclass
class SequenceBank:
    """Reference executions for DTW.

    x: (P, T, D) standardised keyframes, zero past each length; lengths: (P,) int32; valid: (P,)
    bool (False rows are padding, never nearest); shift, scale: (D,) the standardisation
    z = (x - shift) / scale (the training successes' keyframes).
    """

    x: Array
    lengths: Array
    valid: Array
    shift: Array
    scale: Array


def standardisation(positives: Demos) -> tuple[np.ndarray, np.ndarray]:
    """(D,) mean and standard deviation (1 where 0) over every keyframe of the positives."""
    x, lengths = np.asarray(positives.x, np.float64), np.asarray(positives.lengths)
    keyframes = x[np.arange(x.shape[1])[None, :] < lengths[:, None]]
    std = keyframes.std(axis=0)
    return keyframes.mean(axis=0), np.where(std > 0, std, 1.0)


def fit_bank(demos: Demos, shift: np.ndarray, scale: np.ndarray, dtype) -> SequenceBank:
    """The bank of ``demos`` (checked Demos (P, T, D)) standardised by ``shift`` and ``scale`` (D,),
    padded to 8, then the next power of two, in P and T (padding rows are invalid, padding steps
    zeros past each length) so that the banks of every fold and unit share one compiled program."""
    x, lengths = np.asarray(demos.x, np.float64), np.asarray(demos.lengths)
    t = int(lengths.max())
    mask = np.arange(t)[None, :, None] < lengths[:, None, None]
    z = np.where(mask, (x[:, :t] - shift) / scale, 0.0)
    p_pad, t_pad = _padded(len(lengths)) - len(lengths), _padded(t) - t
    z = np.pad(z, ((0, p_pad), (0, t_pad), (0, 0)))
    return SequenceBank(x=to_device(z, dtype), lengths=to_device(np.pad(lengths, (0, p_pad), constant_values=1), np.int32),
                        valid=to_device(np.arange(len(z)) < len(lengths)), shift=to_device(shift, dtype), scale=to_device(scale, dtype))


def _padded(n: int) -> int:
    return max(8, 1 << (int(n) - 1).bit_length())


def pad_banks(banks: list) -> list:
    """Banks padded (invalid rows, zero steps) to one (P, T) so that they stack (fold references)."""
    real = [b for b in banks if b is not None]
    if not real:
        return banks
    p = max(b.x.shape[0] for b in real)
    t = max(b.x.shape[1] for b in real)

    def pad(b):
        if b is None:
            return None
        dp, dt = p - b.x.shape[0], t - b.x.shape[1]
        return b.replace(x=jnp.pad(b.x, ((0, dp), (0, dt), (0, 0))), lengths=jnp.pad(b.lengths, (0, dp), constant_values=1),
                         valid=jnp.pad(b.valid, (0, dp)))

    return [pad(b) for b in banks]


def bank_start(bank: SequenceBank) -> Array:
    """Row 0 of the accumulated cost against every reference: (P, T + 1), 0 then inf."""
    p, t = bank.x.shape[:2]
    return jnp.full((p, t + 1), jnp.inf, bank.x.dtype).at[:, 0].set(0.0)


def _compose(earlier, later):
    p1, q1 = earlier
    p2, q2 = later
    return jnp.minimum(p2, q2 + p1), q1 + q2


def bank_step(bank: SequenceBank, row: Array, x: Array) -> Array:
    """The next row of the accumulated cost: row (P, T + 1) after keyframe t - 1, x (D,) keyframe t
    in data units -> (P, T + 1)."""
    z = (x - bank.shift) / bank.scale
    cost = jnp.sum((bank.x - z) ** 2, axis=-1)  # (P, T)
    diagonal_or_up = jnp.minimum(row[:, 1:], row[:, :-1])  # a_j, j = 1..T
    inner, _ = jax.lax.associative_scan(_compose, (cost + diagonal_or_up, cost), axis=1)
    return jnp.concatenate([jnp.full_like(row[:, :1], jnp.inf), inner], axis=1)


def bank_distances(bank: SequenceBank, row: Array) -> tuple[Array, Array]:
    """(P,) closed-end and (P,) open-end DTW distances of the prefix so far (inf for padding rows)."""
    t = bank.x.shape[1]
    closed = jnp.take_along_axis(row, bank.lengths[:, None], axis=1)[:, 0]
    within = jnp.arange(1, t + 1)[None, :] <= bank.lengths[:, None]
    open_end = jnp.min(jnp.where(within, row[:, 1:], jnp.inf), axis=1)
    hide = lambda a: jnp.sqrt(jnp.where(bank.valid, a, jnp.inf))  # noqa: E731
    return hide(closed), hide(open_end)


def bank_columns(successes: SequenceBank | None, failures: SequenceBank | None, success_row, failure_row) -> dict:
    """{column: value} of the DTW columns the banks allow (module docstring)."""
    out = {}
    if successes is not None:
        closed, open_end = bank_distances(successes, success_row)
        out["dtw_to_successes"] = -jnp.min(closed)
        out["dtw_open_end"] = -jnp.min(open_end)
    if failures is not None:
        out["dtw_to_failures"] = jnp.min(bank_distances(failures, failure_row)[0])
    return out


def dtw_distances(x, x_lengths, y, y_lengths) -> np.ndarray:
    """DTW distance of every pair: x (A, T_a, D), x_lengths (A,), y (B, T_b, D), y_lengths (B,)
    (zero padded past each length; module docstring for the cost) -> (A, B) float64. Numpy,
    the whole-sequence recursion cell by cell (the reference the keyframe steps are tested against)."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    x_lengths, y_lengths = np.asarray(x_lengths, np.int64), np.asarray(y_lengths, np.int64)
    if x.ndim != 3 or y.ndim != 3 or x.shape[-1] != y.shape[-1]:
        raise ValueError(f"pass x (A, T_a, D) and y (B, T_b, D) with one D; got shapes {x.shape} and {y.shape}")
    if x_lengths.shape != x.shape[:1] or y_lengths.shape != y.shape[:1]:
        raise ValueError(f"pass one length per sequence: x_lengths ({x.shape[0]},), y_lengths ({y.shape[0]},); "
                         f"got {x_lengths.shape} and {y_lengths.shape}")
    if np.any(x_lengths < 1) or np.any(x_lengths > x.shape[1]) or np.any(y_lengths < 1) or np.any(y_lengths > y.shape[1]):
        raise ValueError("every length must lie in 1..T_max of its batch")
    cost = np.sum((x[:, None, :, None, :] - y[None, :, None, :, :]) ** 2, axis=-1)  # (A, B, T_a, T_b)
    t_a, t_b = x.shape[1], y.shape[1]
    acc = np.full((t_a + 1, t_b + 1, x.shape[0], y.shape[0]), np.inf)
    acc[0, 0] = 0.0
    # Cells past a sequence's length are computed too but never reach (T_a, T_b) of that pair.
    for i in range(1, t_a + 1):
        for j in range(1, t_b + 1):
            best = np.minimum(np.minimum(acc[i - 1, j], acc[i, j - 1]), acc[i - 1, j - 1])
            acc[i, j] = cost[:, :, i - 1, j - 1] + best
    ends = acc[x_lengths[:, None], y_lengths[None, :], np.arange(x.shape[0])[:, None], np.arange(y.shape[0])[None, :]]
    return np.sqrt(ends)
