"""C-FlowHMM with a state-conditioned mixture base (``CFlowHMMConfig.base_components``)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import logsumexp

import cflow_jax as cj
from conftest import grid_density
from cflow_jax import em
from cflow_jax.data.toy import gap_fraction, toy_clusters
from cflow_jax.emissions import affine, base_distributions, coupling, flow
from cflow_jax.fitting.sweep import select_states


def randomized(params, seed, scale=0.4):
    rng = np.random.default_rng(seed)
    return jax.tree_util.tree_map(lambda a: jnp.asarray(scale * rng.normal(size=a.shape), a.dtype), params)


def random_mixture_flow(seed, dim=2, num_states=3, components=3, **kw):
    cfg = cj.CFlowHMMConfig(num_states=num_states, hidden_width=8, base_components=components, **kw)
    x = jnp.asarray(np.random.default_rng(seed).normal(size=(4 * num_states, dim)))
    w = jnp.tile(jnp.eye(num_states), (4, 1))
    params = randomized(flow.init_params(cfg, jax.random.PRNGKey(seed), x, w), seed + 1)
    # Components spread apart (means of size ~2) so the density is clearly multimodal.
    mix = params.mixture
    means = jnp.asarray(1.5 * np.random.default_rng(seed + 2).normal(size=mix.means.shape), mix.means.dtype)
    log_scales = jnp.full(mix.log_scales.shape, np.log(0.5), mix.log_scales.dtype)  # above the floor: ~ log 0.5
    return cfg, params.replace(mixture=mix.replace(means=means, log_scales=log_scales))


def test_config_validation():
    assert cj.CFlowHMMConfig(num_states=3).base_components == 1
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="base_components"):
            cj.CFlowHMMConfig(num_states=3, base_components=bad)


@pytest.mark.parametrize("base", ["standard"])
def test_init_shapes_have_a_leading_state_axis_and_components_start_apart(base):
    demos, _, _ = toy_clusters(jax.random.PRNGKey(0), 40)
    cfg = cj.CFlowHMMConfig(num_states=3, base=base, base_components=2)
    shift, scale = em.fit_standardizer(demos)
    z = em._standardized(demos.x, shift, scale, demos.mask)
    model = em._initial_model_jit(cfg, jax.random.PRNGKey(0), z, demos.lengths, shift, scale)
    mix = model.emission.mixture
    assert mix.logits.shape == (3, 2) and mix.means.shape == (3, 2, 2) and mix.log_scales.shape == (3, 2, 2)
    # The middle state (1) covers the top and bottom clusters: k-means puts one component on each.
    middle = np.asarray(mix.means[1])
    assert abs(middle[0, 1] - middle[1, 1]) > 1.0, middle
    assert all(np.all(np.isfinite(np.asarray(a))) for a in jax.tree_util.tree_leaves(model.emission))


def test_one_component_is_the_unimodal_model_exactly(x64):
    """base_components=1 builds the same parameters (no mixture leaves) and densities as before;
    an M-component mixture of identical N(0, I) components equals it too."""
    x = jnp.asarray(np.random.default_rng(0).normal(size=(12, 2)))
    w = jnp.tile(jnp.eye(3), (4, 1))
    cfg1 = cj.CFlowHMMConfig(num_states=3, hidden_width=8)
    p1 = flow.init_params(cfg1, jax.random.PRNGKey(3), x, w)
    assert p1.mixture is None
    assert cfg1 == cj.CFlowHMMConfig(num_states=3, hidden_width=8, base_components=1)
    p1 = randomized(p1, 5)
    lp1 = np.asarray(jax.jit(lambda p, v: flow.log_prob(cfg1, p, v))(p1, x))
    z, log_det = jax.jit(lambda p, v: flow.state_inverse(cfg1, p, v[:, None, :], jnp.eye(3)))(p1, x)
    np.testing.assert_allclose(lp1, np.asarray(base_distributions.standard_normal_log_prob(z) + log_det), rtol=1e-12)

    cfg3 = cfg1.replace(base_components=3)
    same = flow.MixtureParams(
        logits=jnp.zeros((3, 3)),
        means=jnp.zeros((3, 3, 2)),
        log_scales=jnp.full((3, 3, 2), affine.softplus_inverse(jnp.asarray(-np.log(cfg3.min_scale))) + np.log(cfg3.min_scale)),
    )
    np.testing.assert_allclose(np.asarray(flow.mixture_log_scales(cfg3, same)), 0.0, atol=1e-12)
    lp3 = np.asarray(jax.jit(lambda p, v: flow.log_prob(cfg3, p, v))(p1.replace(mixture=same), x))
    np.testing.assert_allclose(lp3, lp1, rtol=1e-10, atol=1e-10)


def test_mixture_log_prob_equals_hand_computed_logsumexp(x64):
    cfg, params = random_mixture_flow(11, dim=3, components=2)
    x = jnp.asarray(np.random.default_rng(1).normal(size=(7, 3)))
    got = np.asarray(flow.log_prob(cfg, params, x))  # (7, K)
    mix = params.mixture
    log_w = np.asarray(jax.nn.log_softmax(mix.logits, -1))
    sigma = np.exp(np.asarray(flow.mixture_log_scales(cfg, mix)))
    mu = np.asarray(mix.means)
    zs, log_dets = jax.jit(lambda v: flow.state_inverse(cfg, params, v[:, None, :], jnp.eye(3)))(x)  # (7, K, D), (7, K)
    for k in range(3):
        z, log_det = np.asarray(zs[:, k]), np.asarray(log_dets[:, k])
        comps = []
        for m in range(2):
            u = (z - mu[k, m]) / sigma[k, m]
            comps.append(log_w[k, m] - 0.5 * np.sum(u * u, -1) - np.sum(np.log(sigma[k, m])) - 1.5 * np.log(2 * np.pi))
        want = logsumexp(np.stack(comps, -1), axis=-1) + log_det
        np.testing.assert_allclose(got[:, k], want, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("base", ["standard"])  # gaussian_init: the hand-computed test above
def test_mixture_density_integrates_to_one_and_sampling_agrees(x64, base):
    cfg, params = random_mixture_flow(7, base=base)
    grid, dens, cell = grid_density(lambda v: flow.log_prob(cfg, params, v), 14, 401)  # dens (G, K)
    np.testing.assert_allclose(dens.sum(0) * cell, 1.0, atol=5e-3)
    grid_means = (dens * cell).T @ grid  # (K, 2)
    states = jnp.repeat(jnp.arange(3), 20000)
    draws = np.asarray(jax.jit(lambda k, s: flow.sample(cfg, params, k, s))(jax.random.PRNGKey(3), states))
    assert draws.shape == (60000, 2) and np.all(np.isfinite(draws))
    np.testing.assert_allclose(draws.reshape(3, 20000, 2).mean(1), grid_means, atol=0.1)


def test_sweep_slicing_and_checkpoint_keep_the_mixture(tmp_path):
    demos, _, _ = toy_clusters(jax.random.PRNGKey(0), 20)
    cfg = cj.CFlowHMMConfig(num_states=4, base_components=2, hidden_width=8, num_layers=2)
    shift, scale = em.fit_standardizer(demos)
    z = em._standardized(demos.x, shift, scale, demos.mask)
    padded = em._initial_model_jit(cfg, jax.random.PRNGKey(0), z, demos.lengths, shift, scale, jnp.array([True, True, True, False]))
    small = select_states(padded, 3)
    assert small.num_states == 3 and small.emission.mixture.means.shape == (3, 2, 2)
    np.testing.assert_allclose(cj.log_likelihood(small, demos), cj.log_likelihood(padded, demos), rtol=1e-5)
    cj.save(small, tmp_path / "m")
    back = cj.load(tmp_path / "m")
    assert back.config.base_components == 2
    np.testing.assert_allclose(cj.log_likelihood(back, demos), cj.log_likelihood(small, demos), rtol=1e-6)


def fit_toy_and_sample(base_components: int):
    """A C-FlowHMM with base_components fitted on 40 toy sequences, and 500 sampled sequences (500, 3, 2)."""
    demos, _, _ = toy_clusters(jax.random.PRNGKey(0), 40)
    cfg = cj.CFlowHMMConfig(num_states=3, base_components=base_components, num_layers=1, hidden_width=8, hidden_layers=1,
                            m_step_steps=10, max_iters=8)
    model = cj.fit(cfg, demos, key=jax.random.PRNGKey(0))
    samples, _ = cj.sample(model, jax.random.PRNGKey(1), 500, 3)
    return model, demos, np.asarray(samples.x)


def test_em_fit_with_mixture_base_covers_disjoint_clusters_without_the_gap():
    model, demos, x = fit_toy_and_sample(base_components=2)
    assert np.all(np.isfinite(x)) and x.shape == (500, 3, 2)
    assert gap_fraction(x) < 0.01
    assert np.all(np.isfinite(np.asarray(cj.log_likelihood(model, demos))))


def test_standard_base_on_the_same_data_puts_mass_in_the_gap():
    """The control arm of the test above: one Gaussian per state's base fails its criterion."""
    _, _, x = fit_toy_and_sample(base_components=1)
    assert np.all(np.isfinite(x))
    assert gap_fraction(x) > 0.04  # measured: 0.089 (the mixture base: 0.0007)


def test_base_log_densities_equal_the_distrax_distributions(x64):
    """The hand-written base log-densities used inside EM are the distrax distributions' log_prob."""
    from cflow_jax.emissions import base_distributions as bd

    rng = np.random.default_rng(0)
    z = jnp.asarray(rng.normal(size=(6, 3, 2)))
    np.testing.assert_allclose(bd.standard_normal_log_prob(z), bd.standard_normal(2, z.dtype).log_prob(z), rtol=1e-12)
    cfg = cj.CFlowHMMConfig(num_states=3, base_components=3)
    mix = bd.MixtureParams(logits=jnp.asarray(rng.normal(size=(3, 3))), means=jnp.asarray(rng.normal(size=(3, 3, 2))),
                           log_scales=jnp.asarray(rng.normal(size=(3, 3, 2)) * 0.3))
    codes = jnp.eye(3)
    np.testing.assert_allclose(bd.mixture_log_prob(cfg, mix, z, codes), bd.mixture_distribution(cfg, mix, codes).log_prob(z), rtol=1e-10)
