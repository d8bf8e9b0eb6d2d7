"""Every numeric core gives the same answer under jit and without it (chex.variants), with
chex's shape, finiteness and tree assertions: the inference functions, each emission
family's log-probabilities, one EM step (E-step + M-step) and the monitor features."""

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np

import cflow_jax as cj
from cflow_jax import em, inference
from cflow_jax.emissions import family_of
from cflow_jax.monitor.features import features_core
from conftest import random_hmm_arrays, shapes_hmm

K, T, LENGTH = 3, 7, 5
TINY_FLOW = dict(num_layers=2, hidden_width=8, hidden_layers=1, m_step_steps=2, max_iters=5, capacity="fixed")  # op by op is slow
CONFIGS = {
    "gaussian": cj.GaussianHMMConfig(num_states=K, max_iters=5),
    "cflow": cj.CFlowHMMConfig(num_states=K, **TINY_FLOW),
    "genhmm": cj.GenHMMConfig(num_states=K, num_components=2, **TINY_FLOW),
}


def _arrays():
    log_init, log_trans, log_likes = random_hmm_arrays(np.random.default_rng(0), K, T)
    return jnp.asarray(log_init, jnp.float32), jnp.asarray(log_trans, jnp.float32), jnp.asarray(log_likes, jnp.float32)


def _data():
    return cj.Demos.from_sequences(shapes_hmm(np.random.default_rng(1), 6))


def _starting(config, demos):
    return em.starting_model(config, demos, jax.random.PRNGKey(0), None)


class InferenceVariantsTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_smoother_forward_viterbi(self):
        log_init, log_trans, log_likes = _arrays()
        post = self.variant(inference.smoother)(log_init, log_trans, log_likes, LENGTH)
        chex.assert_shape(post.smoothed, (T, K))
        chex.assert_shape(post.transition_counts, (K, K))
        chex.assert_tree_all_finite(post)
        reference = inference.smoother(log_init, log_trans, log_likes, LENGTH)
        chex.assert_trees_all_close(post, reference, rtol=1e-5, atol=1e-6)
        fwd = self.variant(inference.forward)(log_init, log_trans, log_likes, LENGTH)
        chex.assert_trees_all_close(fwd, inference.forward(log_init, log_trans, log_likes, LENGTH), rtol=1e-5, atol=1e-6)
        path = self.variant(inference.viterbi)(log_init, log_trans, log_likes, LENGTH)
        chex.assert_shape(path, (T,))
        np.testing.assert_array_equal(path, inference.viterbi(log_init, log_trans, log_likes, LENGTH))


class EmissionVariantsTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_log_prob_of_every_family(self):
        demos = _data()
        for name, config in CONFIGS.items():
            model, z = _starting(config, demos)
            log_prob = functools.partial(family_of(config).log_prob, config)
            got = self.variant(log_prob)(model.emission, z)
            chex.assert_shape(got, z.shape[:-1] + (K,))
            chex.assert_tree_all_finite(got)
            chex.assert_trees_all_close(got, log_prob(model.emission, z), rtol=1e-5, atol=1e-5, custom_message=name)


class EMStepVariantsTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_one_em_step(self):
        demos = _data()
        for name in ("gaussian", "cflow"):  # GenHMM's M-step is the same gradient scan (flow_training)
            config = CONFIGS[name]
            model, z = _starting(config, demos)
            opt_state = family_of(config).init_optimizer(config, model.emission)
            key = jax.random.PRNGKey(2)

            def step(model, opt_state, z, lengths, key):
                stats = em.e_step(model, z, lengths)
                return em.m_step(model, opt_state, stats, z, lengths, key)

            got = self.variant(step)(model, opt_state, z, demos.lengths, key)
            want = step(model, opt_state, z, demos.lengths, key)
            chex.assert_tree_all_finite(got[0].emission)
            chex.assert_trees_all_equal_shapes(got, want)
            chex.assert_trees_all_close(got, want, rtol=1e-4, atol=1e-4, custom_message=name)


class MonitorFeatureVariantsTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_features_core(self):
        demos = _data()
        model = cj.fit(CONFIGS["gaussian"], demos, key=0)
        got = self.variant(features_core)(model, demos)
        chex.assert_shape(got, (len(demos), 2))
        chex.assert_tree_all_finite(got)
        chex.assert_trees_all_close(got, features_core(model, demos), rtol=1e-5, atol=1e-5)
