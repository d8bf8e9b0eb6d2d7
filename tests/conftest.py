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
