"""A non-Gaussian toy skill with a known density: banana -> ring -> flipped banana (2-D).

Every sequence visits three hidden states left to right, each for 2 or 3 keyframes
(independently, probability 1/2 each):

* state 0, a banana: u ~ N(0, 1), x = u - 6, y = 0.6 u^2 - 1 + noise * e;
* state 1, a thin ring: angle ~ U(0, 2 pi), radius ~ N(ring_radius, ring_std^2);
* state 2, a flipped banana: x = u + 6, y = -0.6 u^2 + 1 + noise * e.

Because the generating process is known, ``true_log_likelihood`` gives each sequence's
exact log p(x_1:T) (the sum over the duration triples that fit its length), the ceiling
a model's held-out log-likelihood can approach as data grows. A Gaussian state cannot
follow the ring; a flow can, if its capacity is large enough (a 0.15-thick ring of radius
3 needs each direction contracted about 20-fold).
"""

from __future__ import annotations

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np

from cflow_jax.data.demos import Demos, default_float_dtype
from cflow_jax.data.validation import key_data

__all__ = ["ring_banana", "ring_banana_log_likelihood"]

_BANANA_SHIFT = 6.0
_CURVE = 0.6


def _banana_log_density(p: np.ndarray, sign: float, noise: float) -> np.ndarray:
    u = p[..., 0] - sign * _BANANA_SHIFT
    resid = p[..., 1] - sign * (-_CURVE * u * u + 1.0)
    return -0.5 * u * u - 0.5 * (resid / noise) ** 2 - math.log(2 * math.pi * noise)


def _ring_log_density(p: np.ndarray, radius: float, std: float) -> np.ndarray:
    r = np.maximum(np.hypot(p[..., 0], p[..., 1]), 1e-12)
    return -0.5 * ((r - radius) / std) ** 2 - math.log(math.sqrt(2 * math.pi) * std) - np.log(2 * math.pi * r)


def ring_banana_log_likelihood(demos: Demos, ring_radius: float = 3.0, ring_std: float = 0.15, noise: float = 0.15) -> np.ndarray:
    """Exact log p(x_1:T) of each sequence under the generating process. -> (R,) float64."""
    x = np.asarray(demos.x, np.float64)
    lengths = np.asarray(demos.lengths)
    dens = np.stack(
        [_banana_log_density(x, -1.0, noise), _ring_log_density(x, ring_radius, ring_std), _banana_log_density(x, 1.0, noise)], -1
    )  # (R, T, 3)
    out = np.full(len(lengths), -np.inf)
    for durations in itertools.product((2, 3), repeat=3):
        states = np.repeat(np.arange(3), durations)
        fits = lengths == len(states)
        if not fits.any():
            continue
        ll = dens[:, : len(states)][:, np.arange(len(states)), states].sum(axis=1) + 3 * math.log(0.5)
        out = np.where(fits, np.logaddexp(out, ll), out)
    return out


def ring_banana(key, num_sequences: int, ring_radius: float = 3.0, ring_std: float = 0.15, noise: float = 0.15) -> Demos:
    """num_sequences sequences (T = 6..9 keyframes, D = 2) of the banana -> ring -> banana skill.

    Deterministic under ``key`` (a jax PRNGKey). Their exact log-likelihoods:
    ``ring_banana_log_likelihood(demos, ring_radius, ring_std, noise)``.
    """
    if not isinstance(num_sequences, (int, np.integer)) or num_sequences < 1:
        raise ValueError(f"num_sequences must be an integer >= 1; got {num_sequences!r}")
    if not (ring_radius > 0 and ring_std > 0 and noise > 0):
        raise ValueError("ring_radius, ring_std and noise must be > 0")
    rng = np.random.default_rng(np.asarray(key_data(key)).tolist())
    durations = rng.integers(2, 4, size=(num_sequences, 3))
    t_max = 9
    x = np.zeros((num_sequences, t_max, 2))
    for r in range(num_sequences):
        t = 0
        for state, d in enumerate(durations[r]):
            for _ in range(d):
                if state == 1:
                    a, rad = rng.uniform(0, 2 * np.pi), ring_radius + ring_std * rng.normal()
                    x[r, t] = rad * np.cos(a), rad * np.sin(a)
                else:
                    sign = -1.0 if state == 0 else 1.0
                    u = rng.normal()
                    x[r, t] = u + sign * _BANANA_SHIFT, sign * (-_CURVE * u * u + 1.0) + noise * rng.normal()
                t += 1
    lengths = durations.sum(axis=1).astype(np.int32)
    return Demos(x=jnp.asarray(x.astype(default_float_dtype())), lengths=jnp.asarray(lengths))
