"""A near-miss family whose goal is a set, not a point: placing an object on the edge of a round table.

Every demonstration is one reach in the plane from near the origin to a point on an arc: the
near edge of a round table (centre ``ARC_CENTRE``, radius ``ARC_RADIUS`` m), anywhere within
``ARC_HALF_ANGLE`` of the point nearest the robot. The reach follows a minimum-jerk profile
(at rest at both ends) along a straight line bent sideways by a random bump, over 1000
samples in 2 s. A near-miss of a demonstration is the same reach ending off the arc along the
radius through its goal: inside the edge (on the table, too far) or outside it (short of the
edge), by ``offset_range`` m, the side drawn with probability 1/2. Successes therefore end
anywhere along a curve; the near-misses end beside it, some inside the region the successes'
ends span (a Gaussian of the ends covers the inner side of the arc's middle).

Keyframes are drawn as ``lasa_keyframes`` draws them (the first and last sample, K - 2 inner
samples uniformly, K uniform in min..max_keyframes), features [x, y, vx, vy] (m, m/s) with
Gaussian noise of ``noise`` m on the positions. Demo ids 0..num_demos - 1; a demonstration's
successes and near-misses share its id (``train_test_split`` keeps them on one side).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from cflow_jax.data.demos import Demos, default_float_dtype
from cflow_jax.data.lasa import LasaKeyframes
from cflow_jax.data.validation import as_key, key_data

__all__ = ["ARC_CENTRE", "ARC_HALF_ANGLE", "ARC_RADIUS", "arc_goal_keyframes", "arc_goal_distance"]

ARC_CENTRE = (0.0, 1.0)
"""The table's centre (m); the robot reaches from near (0, 0)."""
ARC_RADIUS = 0.5
"""The table's radius (m)."""
ARC_HALF_ANGLE = np.pi / 3
"""Successes end within this angle (rad) of the edge point nearest the robot: a 120-degree arc."""
_SAMPLES, _DURATION = 1000, 2.0


def _reach(start: np.ndarray, end: np.ndarray, bump: float) -> np.ndarray:
    """(1000, 4) [x, y, vx, vy] of a minimum-jerk reach from start to end, bent sideways by ``bump`` m."""
    tau = np.linspace(0.0, 1.0, _SAMPLES)
    u = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    line = end - start
    normal = np.array([-line[1], line[0]]) / np.linalg.norm(line)
    pos = start + u[:, None] * line + bump * np.sin(np.pi * u)[:, None] * normal
    vel = np.gradient(pos, axis=0) * (_SAMPLES - 1) / _DURATION
    return np.concatenate([pos, vel], axis=1)


def _keyframe_indices(rng, count: int) -> np.ndarray:
    inner = np.sort(rng.choice(np.arange(1, _SAMPLES - 1), size=count - 2, replace=False))
    return np.concatenate([[0], inner, [_SAMPLES - 1]])


def arc_goal_distance(points) -> np.ndarray:
    """(..., 2) positions -> (...) signed radial distance to the table's edge (m; > 0 outside the
    table, < 0 on it)."""
    p = np.asarray(points, np.float64) - np.asarray(ARC_CENTRE)
    return np.linalg.norm(p, axis=-1) - ARC_RADIUS


def arc_goal_keyframes(key, num_demos: int = 60, sequences_per_demo: int = 1, min_keyframes: int = 5, max_keyframes: int = 8,
                       offset_range: tuple[float, float] = (0.06, 0.15), noise: float = 0.005) -> LasaKeyframes:
    """Successes that end anywhere along an arc, and near-misses that end off it (module docstring).

    key: a jax PRNGKey or an int seed. Returns R = num_demos * sequences_per_demo success and
    as many near-miss sequences, Demos of shape (R, max_keyframes, 4) ordered demo-major, in the
    container of ``lasa_keyframes`` (shape "arc_goal"); split them with ``train_test_split``.
    """
    if not isinstance(num_demos, (int, np.integer)) or num_demos < 2:
        raise ValueError(f"num_demos must be an integer >= 2; got {num_demos!r}")
    if not isinstance(sequences_per_demo, (int, np.integer)) or sequences_per_demo < 1:
        raise ValueError(f"sequences_per_demo must be an integer >= 1; got {sequences_per_demo!r}")
    if not (2 <= min_keyframes <= max_keyframes):
        raise ValueError(f"need 2 <= min_keyframes <= max_keyframes; got {min_keyframes}, {max_keyframes}")
    low, high = (float(v) for v in offset_range)
    if not (0.0 < low <= high < ARC_RADIUS):
        raise ValueError(f"offset_range must satisfy 0 < low <= high < {ARC_RADIUS} (m); got {offset_range}")
    if not noise >= 0:
        raise ValueError(f"noise must be >= 0 (m); got {noise}")
    rng = np.random.default_rng(np.asarray(key_data(as_key(key)), np.uint32).tolist())
    centre = np.asarray(ARC_CENTRE)
    success, near_miss, lengths_s, lengths_n = [], [], [], []
    for _ in range(num_demos):
        angle = -np.pi / 2 + rng.uniform(-ARC_HALF_ANGLE, ARC_HALF_ANGLE)
        radial = np.array([np.cos(angle), np.sin(angle)])
        start = rng.normal(0.0, 0.02, 2)
        bump = rng.uniform(-0.05, 0.05)
        offset = rng.uniform(low, high) * rng.choice([-1.0, 1.0])
        paths = (_reach(start, centre + ARC_RADIUS * radial, bump), _reach(start, centre + (ARC_RADIUS + offset) * radial, bump))
        for path, out, lengths in zip(paths, (success, near_miss), (lengths_s, lengths_n)):
            for _ in range(sequences_per_demo):
                count = int(rng.integers(min_keyframes, max_keyframes + 1))
                x = path[_keyframe_indices(rng, count)].copy()
                x[:, :2] += rng.normal(0.0, noise, (count, 2))
                out.append(np.pad(x, ((0, max_keyframes - count), (0, 0))))
                lengths.append(count)
    ids = np.repeat(np.arange(num_demos), sequences_per_demo).astype(np.int64)

    def demos(x, lengths) -> Demos:
        return Demos(x=jnp.asarray(np.stack(x).astype(default_float_dtype())), lengths=jnp.asarray(lengths, jnp.int32), ids=ids)

    return LasaKeyframes(success=demos(success, lengths_s), near_miss=demos(near_miss, lengths_n), success_ids=ids,
                         near_miss_ids=ids.copy(), shape="arc_goal")
