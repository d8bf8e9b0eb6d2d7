import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax
import numpy as np
import pytest


@pytest.fixture
def x64():
    """Runs a test in float64."""
    with jax.enable_x64(True):
        yield


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def random_hmm_arrays(rng, num_states, num_steps):
    """Random log initial (K,), log transition (K, K) and log-likelihoods (T, K) in float64."""
    init = rng.dirichlet(np.ones(num_states))
    trans = rng.dirichlet(np.ones(num_states), size=num_states)
    log_likes = rng.normal(scale=2.0, size=(num_steps, num_states))
    return np.log(init), np.log(trans), log_likes


# One small flow config for most fits: every distinct config (and data shape) compiles its own EM program.
SMALL_FLOW = dict(num_layers=2, hidden_width=16, hidden_layers=1, m_step_steps=10, max_iters=40)


def shapes_hmm(rng, num_sequences, noise=0.15):
    """3 left-to-right states, 2-3 keyframes each: a banana, a ring, a flipped banana (2-D)."""
    seqs = []
    for _ in range(num_sequences):
        points = []
        for k, duration in enumerate(rng.integers(2, 4, size=3)):
            for _ in range(duration):
                u = rng.normal()
                if k == 0:
                    points.append([u - 4.0, 0.6 * u * u - 1.0 + noise * rng.normal()])
                elif k == 1:
                    a, r = rng.uniform(0, 2 * np.pi), 1.5 + noise * rng.normal()
                    points.append([r * np.cos(a), r * np.sin(a)])
                else:
                    points.append([u + 4.0, -0.6 * u * u + 1.0 + noise * rng.normal()])
        seqs.append(np.array(points))
    return seqs
