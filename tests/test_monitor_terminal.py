"""The log terminal probability in log space, against float64 brute-force enumeration."""

import itertools
import subprocess
import sys
import textwrap

import chex
import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings, strategies as st
from scipy.special import logsumexp

import cflow_jax as cj
from cflow_jax import inference
from conftest import random_hmm_arrays


def brute_log_terminal(log_init, log_trans, log_likes, log_end, length):
    """log sum_k p(s_T = k | x_{1:T}) end_k by enumerating every state path (float64)."""
    k = log_init.shape[0]
    paths = np.array(list(itertools.product(range(k), repeat=length)))
    scores = log_init[paths[:, 0]] + log_likes[np.arange(length), paths].sum(1)
    for t in range(1, length):
        scores = scores + log_trans[paths[:, t - 1], paths[:, t]]
    return logsumexp(scores + log_end[paths[:, -1]]) - logsumexp(scores)


def log_terminal(log_init, log_trans, log_likes, log_end, length):
    fwd = inference.log_forward(log_init, log_trans, log_likes, length)
    return jax.nn.logsumexp(fwd.log_filtered[length - 1] + log_end)


class LogTerminalTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    @settings(max_examples=30, deadline=None)
    @given(
        k=st.integers(1, 3),
        t=st.integers(1, 5),
        pad=st.integers(0, 2),
        scale=st.sampled_from([1.0, 30.0, 300.0]),
        seed=st.integers(0, 10_000),
    )
    def test_float32_matches_float64_brute_force(self, k, t, pad, scale, seed):
        rng = np.random.default_rng(seed)
        log_init, log_trans, log_likes = random_hmm_arrays(rng, k, t + pad)
        log_likes = scale * log_likes
        end = rng.dirichlet(np.ones(k)) * (rng.uniform(size=k) < 0.6)
        end[rng.integers(k)] += 0.1  # at least one end state
        with np.errstate(divide="ignore"):
            log_end = np.log(end / end.sum())
        # the reference sees the very float32 inputs, so only the computation differs
        inputs32 = [np.asarray(a, np.float32) for a in (log_init, log_trans, log_likes, log_end)]
        expected = brute_log_terminal(*(a.astype(np.float64) for a in inputs32), t)
        got = self.variant(log_terminal, static_argnums=4)(*inputs32, t)
        chex.assert_shape(got, ())
        assert got.dtype == jnp.float32
        assert abs(float(got) - expected) <= 1e-3 * abs(expected) + 1e-4, (float(got), expected)

    @chex.variants(with_jit=True, without_jit=True)
    def test_log_forward_agrees_with_the_probability_forward(self):
        rng = np.random.default_rng(1)
        log_init, log_trans, log_likes = random_hmm_arrays(rng, 4, 9)
        lf = self.variant(inference.log_forward)(log_init, log_trans, log_likes, 7)
        pf = inference.forward(log_init, log_trans, log_likes, 7)
        np.testing.assert_allclose(np.exp(lf.log_filtered), pf.filtered, rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(lf.log_normalizers, pf.log_normalizers, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(lf.log_marginal, pf.log_marginal, rtol=1e-6)
        # the predicted belief is the filtered one pushed through the transitions
        predicted = pf.filtered[:-1] @ np.exp(log_trans)
        np.testing.assert_allclose(np.exp(lf.log_predicted[1:7]), predicted[:6], rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(lf.log_predicted[0], log_init, rtol=1e-6)


def test_masked_states_give_no_nan():
    rng = np.random.default_rng(2)
    log_init, log_trans, log_likes = random_hmm_arrays(rng, 4, 6)
    active = np.array([True, True, True, False])
    log_init = np.where(active, log_init, -np.inf)
    log_trans = np.where(active[None, :], log_trans, -np.inf)
    log_likes = np.where(active, log_likes, -np.inf)
    fwd = inference.log_forward(log_init, log_trans, log_likes, 5)
    assert not np.any(np.isnan(np.asarray(fwd.log_filtered)))
    np.testing.assert_array_equal(np.asarray(fwd.log_filtered)[:, 3], -np.inf)
    assert np.all(np.isfinite(np.asarray(fwd.log_normalizers)))


def _stuck_model(depth):
    """Two 1-D unit-variance states, only state 1 ends; the demo sits on state 0's mean, so
    log p(s_T = 1 | x) is about -depth."""
    gap = np.sqrt(2.0 * depth)
    model = cj.gaussian_hmm([0.5, 0.5], [[0.9, 0.1], [0.1, 0.9]], [[0.0], [gap]], [[[1.0]], [[1.0]]], end_probs=[0.0, 1.0])
    return model, [np.zeros((4, 1))]


SCRIPT = textwrap.dedent(
    """
    import sys, jax
    jax.config.update("jax_enable_x64", sys.argv[1] == "64")
    import numpy as np, cflow_jax as cj
    from test_monitor_terminal import _stuck_model
    out = []
    for depth in (50.0, 202.0, 700.0):
        model, demo = _stuck_model(depth)
        out.append(float(cj.log_terminal_probability(model, demo)[0]))
        out.append(float(cj.monitor_features(model, demo)[0, 1]))
    print(repr(out))
    """
)


def test_float32_equals_float64_down_to_minus_700():
    import os

    here = os.path.dirname(__file__)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([here, os.path.dirname(here), os.environ.get("PYTHONPATH", "")]))
    values = {}
    for bits in ("32", "64"):
        run = subprocess.run([sys.executable, "-c", SCRIPT, bits], capture_output=True, text=True, env=env, check=True)
        values[bits] = np.array(eval(run.stdout.strip().splitlines()[-1]))
    np.testing.assert_allclose(values["32"], values["64"], rtol=1e-3)
    assert values["64"][-1] < -690 and values["64"][-2] < -690  # really down at -700
    # terminal_probability keeps its meaning: the exponential of the log form
    model, demo = _stuck_model(50.0)
    np.testing.assert_allclose(np.log(np.asarray(cj.terminal_probability(model, demo))), values["32"][0], rtol=1e-4)
