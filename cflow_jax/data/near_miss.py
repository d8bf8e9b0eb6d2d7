"""Near-miss families: dense trajectories perturbed the ways real executions go wrong.

A near-miss (NM) achieves the task up to a point but not fully. Four families, each a
perturbation of a successful dense trajectory p(u) (u = i / (N - 1) the normalised sample
time, N samples) with sizes relative to the demonstration's extent, ``diag`` = the
diagonal of its position bounding box. Every size is drawn per sequence, uniformly in the
range given (the constants below):

``"truncation"``  stops short: the trajectory cut to its first round(f N) samples,
                  f in ``TRUNCATION_RANGE`` = [0.5, 0.85] (the cut itself is made where the
                  keyframes are drawn, ``cflow_jax.data.lasa``); positions unchanged.
``"end_offset"``  ends beside the goal: p(u) + w(u) r diag (cos a, sin a), with
                  w = smoothstep((u - u_0) / (1 - u_0)) growing from 0 at the onset u_0 in
                  ``END_OFFSET_ONSET`` = [0.5, 0.7] to 1 at the end, r in
                  ``END_OFFSET_DISTANCE`` = [0.1, 0.2] and a uniform direction a; the last
                  sample lies exactly r diag from the goal.
``"detour"``      a mid-course bump that returns to the path: p(u) + b(u) r diag n, with
                  b = cos^2(pi (u - c) / (2 h)) on |u - c| < h (0 elsewhere, peak 1 at c),
                  centre c in ``DETOUR_CENTRE`` = [0.3, 0.7], half-width h in
                  ``DETOUR_HALF_WIDTH`` = [0.08, 0.15], r in ``DETOUR_AMPLITUDE`` =
                  [0.15, 0.3], n the unit normal of the path at c, on the side where the
                  peak lies farther from the whole path (a bump toward another stretch
                  of the path would not leave it); it ends at the goal. ``peak`` is the
                  sample nearest c.
``"time_warp"``   the same path at the wrong speed: p(phi(u)) with the monotone warp
                  phi(u) = u + a sin(m pi u) / (m pi), m in {1, 2}, |a| in
                  ``TIME_WARP_STRENGTH`` = [0.5, 0.8], sign random (phi(0) = 0, phi(1) = 1,
                  speed factor phi' = 1 + a cos(m pi u) between 1 - |a| and 1 + |a|): m = 1
                  starts fast and ends slow or the reverse, m = 2 is fast (slow) at both
                  ends and slow (fast) in the middle. Positions stay on the success path
                  (linear interpolation between its samples).

Velocities (``velocity="finite_difference"``, the default) are the finite differences of
the perturbed positions, ``np.gradient`` over the dense samples divided by the demo's dt,
for successes and NMs alike. ``velocity="stored"`` keeps the data set's stored velocity v,
carried through the perturbation: v(phi(u)) phi'(u) for the time warp, v + d/dt of the
displacement (finite differences) for end offset and detour.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np

__all__ = [
    "NEAR_MISS_FAMILIES",
    "VELOCITIES",
    "TRUNCATION_RANGE",
    "END_OFFSET_DISTANCE",
    "END_OFFSET_ONSET",
    "DETOUR_AMPLITUDE",
    "DETOUR_CENTRE",
    "DETOUR_HALF_WIDTH",
    "TIME_WARP_STRENGTH",
    "Perturbed",
    "check_family",
    "check_velocity",
    "finite_difference_velocity",
    "perturb",
]

NEAR_MISS_FAMILIES: tuple[str, ...] = ("truncation", "end_offset", "detour", "time_warp")
VELOCITIES: tuple[str, ...] = ("finite_difference", "stored")

TRUNCATION_RANGE = (0.5, 0.85)
END_OFFSET_DISTANCE = (0.1, 0.2)
END_OFFSET_ONSET = (0.5, 0.7)
DETOUR_AMPLITUDE = (0.15, 0.3)
DETOUR_CENTRE = (0.3, 0.7)
DETOUR_HALF_WIDTH = (0.08, 0.15)
TIME_WARP_STRENGTH = (0.5, 0.8)

_TANGENT_HALF_SPAN = 10  # samples on each side of the detour centre for the path direction


def check_family(family) -> str:
    if family not in NEAR_MISS_FAMILIES:
        raise ValueError(f"unknown near-miss family {family!r}; choose one of {list(NEAR_MISS_FAMILIES)}")
    return family


def check_velocity(velocity) -> str:
    if velocity not in VELOCITIES:
        raise ValueError(f"velocity must be one of {list(VELOCITIES)}; got {velocity!r}")
    return velocity


def finite_difference_velocity(positions: np.ndarray, dt) -> np.ndarray:
    """np.gradient of positions along the sample axis, divided by dt.

    positions: (..., N, P); dt: scalar or an array broadcasting against positions[..., 0, 0]
    (e.g. (num_demos,) for (num_demos, N, P)). -> (..., N, P).
    """
    dt = np.asarray(dt, np.float64)
    return np.gradient(positions, axis=-2) / dt[..., None, None]


class Perturbed(NamedTuple):
    """Dense NM trajectories of every (demo, draw).

    states: (num_demos, per_demo, N, 2 P) positions then velocities.
    peak: (num_demos, per_demo) int, the detour's peak sample (-1 for other families).
    """

    states: np.ndarray
    peak: np.ndarray


def _uniform(key, shape, bounds) -> np.ndarray:
    return np.asarray(jax.random.uniform(key, shape, minval=bounds[0], maxval=bounds[1]), np.float64)


def _smoothstep(s: np.ndarray) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def _end_offset(key, positions, diag, shape, u):
    k_r, k_onset, k_angle = jax.random.split(key, 3)
    r = _uniform(k_r, shape, END_OFFSET_DISTANCE) * diag[:, None]
    onset = _uniform(k_onset, shape, END_OFFSET_ONSET)
    angle = _uniform(k_angle, shape, (0.0, 2.0 * np.pi))
    w = _smoothstep((u[None, None, :] - onset[..., None]) / (1.0 - onset[..., None]))  # (D, S, N)
    direction = np.stack([np.cos(angle), np.sin(angle)], -1)  # (D, S, 2)
    return w[..., None] * (r[..., None] * direction)[:, :, None, :]


def _detour(key, positions, diag, shape, u):
    k_r, k_c, k_h = jax.random.split(key, 3)
    n = positions.shape[1]
    r = _uniform(k_r, shape, DETOUR_AMPLITUDE) * diag[:, None]
    centre = _uniform(k_c, shape, DETOUR_CENTRE)
    half = _uniform(k_h, shape, DETOUR_HALF_WIDTH)
    peak = np.rint(centre * (n - 1)).astype(np.int64)
    lo = np.clip(peak - _TANGENT_HALF_SPAN, 0, n - 1)
    hi = np.clip(peak + _TANGENT_HALF_SPAN, 0, n - 1)
    demo = np.arange(shape[0])[:, None]
    tangent = positions[demo, hi] - positions[demo, lo]  # (D, S, 2)
    norm = np.linalg.norm(tangent, axis=-1, keepdims=True)
    tangent = np.where(norm > 0, tangent / np.maximum(norm, 1e-300), np.array([1.0, 0.0]))
    normal = np.stack([-tangent[..., 1], tangent[..., 0]], -1)
    sides = np.stack([normal, -normal], axis=2)  # (D, S, 2, 2)
    tops = positions[demo, peak][:, :, None, :] + r[..., None, None] * sides
    clearance = np.linalg.norm(tops[:, :, :, None, :] - positions[:, None, None, :, :], axis=-1).min(-1)  # (D, S, 2)
    normal = np.where((clearance[..., 0] >= clearance[..., 1])[..., None], normal, -normal)
    s = (u[None, None, :] - centre[..., None]) / half[..., None]
    bump = np.where(np.abs(s) < 1.0, np.cos(0.5 * np.pi * s) ** 2, 0.0)  # (D, S, N)
    return bump[..., None] * (r[..., None] * normal)[:, :, None, :], peak


def _warp(key, shape, u):
    """phi(u) (D, S, N) and phi'(u)."""
    k_a, k_sign, k_m = jax.random.split(key, 3)
    a = _uniform(k_a, shape, TIME_WARP_STRENGTH)
    a = a * np.where(np.asarray(jax.random.bernoulli(k_sign, 0.5, shape)), 1.0, -1.0)
    m = np.asarray(jax.random.randint(k_m, shape, 1, 3), np.float64)
    arg = m[..., None] * np.pi * u[None, None, :]
    phi = u[None, None, :] + a[..., None] * np.sin(arg) / (m[..., None] * np.pi)
    dphi = 1.0 + a[..., None] * np.cos(arg)
    return np.clip(phi, 0.0, 1.0), dphi


def _interpolate(values, position):
    """values (D, N, P) read at fractional sample positions (D, S, N') -> (D, S, N', P)."""
    n = values.shape[1]
    lo = np.clip(np.floor(position).astype(np.int64), 0, n - 2)
    frac = (position - lo)[..., None]
    demo = np.arange(values.shape[0])[:, None, None]
    return values[demo, lo] * (1.0 - frac) + values[demo, lo + 1] * frac


def perturb(family: str, key, positions: np.ndarray, stored_velocity: np.ndarray, dt: np.ndarray, per_demo: int, velocity: str = "finite_difference") -> Perturbed:
    """Dense NM trajectories of one family, ``per_demo`` draws from each demonstration.

    positions, stored_velocity: (num_demos, N, P) float64; dt: (num_demos,) sample spacing.
    The sizes are drawn under ``key`` (module docstring); "truncation" leaves the
    trajectory unchanged (the cut is made when keyframes are drawn).
    """
    check_family(family)
    check_velocity(velocity)
    num_demos, n, _ = positions.shape
    shape = (num_demos, per_demo)
    u = np.arange(n) / (n - 1)
    diag = np.linalg.norm(positions.max(axis=1) - positions.min(axis=1), axis=-1)  # (D,)
    peak = np.full(shape, -1, dtype=np.int64)
    tiled = np.broadcast_to(positions[:, None], (num_demos, per_demo, *positions.shape[1:]))
    stored = np.broadcast_to(stored_velocity[:, None], tiled.shape)
    dt_b = np.broadcast_to(np.asarray(dt, np.float64)[:, None], shape)
    if family == "truncation":
        pos, vel = tiled, stored
    elif family == "time_warp":
        phi, dphi = _warp(key, shape, u)
        pos = _interpolate(positions, phi * (n - 1))
        vel = _interpolate(stored_velocity, phi * (n - 1)) * dphi[..., None]
    else:
        if family == "end_offset":
            displacement = _end_offset(key, positions, diag, shape, u)
        else:
            displacement, peak = _detour(key, positions, diag, shape, u)
        pos = tiled + displacement
        vel = stored + finite_difference_velocity(displacement, dt_b)
    if velocity == "finite_difference":
        vel = finite_difference_velocity(pos, dt_b)
    return Perturbed(states=np.concatenate([pos, vel], axis=-1), peak=peak)
