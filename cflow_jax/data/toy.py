"""The toy data set of the disjoint-cluster limitation (thesis figure 5.10).

Four isotropic Gaussian clusters in 2-D: ``left`` (-3, 0), two middle clusters ``top``
(0, 1.5) and ``bottom`` (0, -1.5), and ``right`` (3, 0), std 0.3. The two middle clusters
are ONE hidden state, "middle". Every sequence goes left -> middle (top or bottom, each with
probability 1/2, fixed for the whole sequence) -> right; each stage lasts
``keyframes_per_state`` keyframes (drawn independently from its cluster), so
T = 3 * keyframes_per_state.

A density that covers the middle state with a single connected mode puts mass into the
empty gap between the two middle clusters; ``TOY_GAP_REGION`` is that gap and
``gap_fraction`` measures how much of a sample falls inside it.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cflow_jax.data.demos import Demos, default_float_dtype

__all__ = [
    "TOY_LEFT",
    "TOY_MIDDLE_TOP",
    "TOY_MIDDLE_BOTTOM",
    "TOY_RIGHT",
    "TOY_STD",
    "TOY_STATE_NAMES",
    "GapRegion",
    "TOY_GAP_REGION",
    "toy_clusters",
    "gap_fraction",
]

TOY_LEFT = (-3.0, 0.0)
TOY_MIDDLE_TOP = (0.0, 1.5)
TOY_MIDDLE_BOTTOM = (0.0, -1.5)
TOY_RIGHT = (3.0, 0.0)
TOY_STD = 0.3
TOY_STATE_NAMES = ("left", "middle", "right")
"""Hidden state k of ``states`` is ``TOY_STATE_NAMES[k]``."""


class GapRegion(NamedTuple):
    """An open axis-aligned box x_min < x < x_max, y_min < y < y_max."""

    x_min: float
    x_max: float
    y_min: float
    y_max: float

    def contains(self, points) -> np.ndarray:
        """(..., 2) points -> (...) bool, True strictly inside the box."""
        p = np.asarray(points, dtype=np.float64)
        return (
            (p[..., 0] > self.x_min) & (p[..., 0] < self.x_max) & (p[..., 1] > self.y_min) & (p[..., 1] < self.y_max)
        )


TOY_GAP_REGION = GapRegion(x_min=-0.6, x_max=0.6, y_min=-0.6, y_max=0.6)
"""The empty box |x| < 0.6, |y| < 0.6 between the two middle clusters. With the default
parameters it lies 3 std from the middle clusters and 8 std from left/right, so about 0.1 %
of true middle keyframes (and essentially no others) fall inside it."""


def toy_clusters(
    key,
    num_sequences: int = 100,
    keyframes_per_state: int = 1,
    left=TOY_LEFT,
    middle_top=TOY_MIDDLE_TOP,
    middle_bottom=TOY_MIDDLE_BOTTOM,
    right=TOY_RIGHT,
    std: float = TOY_STD,
) -> tuple[Demos, np.ndarray, np.ndarray]:
    """Draws the toy sequences. Deterministic under ``key`` (a jax PRNGKey).

    Returns (demos, states, middle_cluster):
      demos: Demos (R, T, 2), R = num_sequences, T = 3 * keyframes_per_state, all full length;
      states: (R, T) int, 0 = left, 1 = middle, 2 = right;
      middle_cluster: (R,) int, 0 = the sequence visits ``middle_top``, 1 = ``middle_bottom``.
    """
    if not isinstance(num_sequences, (int, np.integer)) or num_sequences < 1:
        raise ValueError(f"num_sequences must be an integer >= 1; got {num_sequences!r}")
    if not isinstance(keyframes_per_state, (int, np.integer)) or keyframes_per_state < 1:
        raise ValueError(f"keyframes_per_state must be an integer >= 1; got {keyframes_per_state!r}")
    if not float(std) > 0:
        raise ValueError(f"std must be positive; got {std!r}")
    centers = np.array([left, middle_top, middle_bottom, right], dtype=np.float64)
    if centers.shape != (4, 2):
        raise ValueError("left, middle_top, middle_bottom and right must each be a 2-D point (x, y)")

    k_choice, k_noise = jax.random.split(key)
    middle_cluster = np.asarray(jax.random.bernoulli(k_choice, 0.5, (num_sequences,))).astype(np.int64)
    states = np.repeat(np.arange(3), keyframes_per_state)[None, :].repeat(num_sequences, axis=0)  # (R, T)
    cluster = np.where(states == 0, 0, np.where(states == 2, 3, 1 + middle_cluster[:, None]))  # (R, T) in 0..3
    noise = np.asarray(jax.random.normal(k_noise, (*states.shape, 2)), dtype=np.float64)
    x = centers[cluster] + float(std) * noise
    lengths = np.full((num_sequences,), states.shape[1], dtype=np.int32)
    demos = Demos(x=jnp.asarray(x.astype(default_float_dtype())), lengths=jnp.asarray(lengths))
    return demos, states.astype(np.int64), middle_cluster


def gap_fraction(points, region: GapRegion = TOY_GAP_REGION) -> float:
    """Fraction of (N, 2) points (any (..., 2) array is flattened) strictly inside ``region``."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim < 1 or p.shape[-1] != 2:
        raise ValueError(f"points must have shape (N, 2); got {p.shape}")
    p = p.reshape(-1, 2)
    if p.shape[0] == 0:
        raise ValueError("no points given: gap_fraction needs at least one point")
    return float(np.mean(region.contains(p)))
