"""C-FlowHMM: coupling layers, densities, Gaussian limits, EM and the public functions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cflow_jax as cj
from conftest import SMALL_FLOW as SMALL, badly_scaled_sequences, grid_density, shapes_hmm
from cflow_jax import em
from cflow_jax.emissions import affine, base_distributions, coupling, flow
from cflow_jax.fitting import flow_start


def randomized(params, key, scale=0.4):
    """Every leaf replaced by N(0, scale^2) draws (not the identity start). numpy draws:
    one jax.random call per leaf shape would each compile a kernel."""
    rng = np.random.default_rng(np.asarray(jax.random.key_data(key) if hasattr(jax.random, "key_data") else key).ravel())
    return jax.tree_util.tree_map(lambda a: jnp.asarray(scale * rng.normal(size=a.shape), a.dtype), params)


def random_flow(key, dim, num_states=3, **kw):
    cfg = cj.CFlowHMMConfig(num_states=num_states, hidden_width=8, **kw)
    x = jnp.zeros((num_states, dim))
    params = flow.init_params(cfg, key, x, jnp.eye(num_states))
    return cfg, randomized(params, jax.random.fold_in(key, 1))


def all_finite(model) -> bool:
    leaves = [np.asarray(a) for a in jax.tree_util.tree_leaves(model.emission)]
    leaves += [np.asarray(model.log_initial), np.asarray(model.log_end)]
    return all(np.all(np.isfinite(a)) for a in leaves)


# ---------------------------------------------------------------------------- layers


@pytest.mark.parametrize("dim, num_layers", [(1, 3), (3, 4), (4, 1)])
def test_coupling_inverse_of_forward_and_log_det_match_jacobian(x64, dim, num_layers):
    key = jax.random.PRNGKey(dim * 10 + num_layers)
    params = coupling.init_couplings(key, dim, 3, num_layers, 8, 2)
    params = randomized(params, jax.random.fold_in(key, 1), scale=0.7)
    x = jax.random.normal(jax.random.fold_in(key, 2), (dim,)) * 2

    @jax.jit
    def check(c):
        z, log_det = coupling.inverse(params, x, c, scale_bound=1.5)
        back, log_det_fwd = coupling.forward(params, z, c, scale_bound=1.5)
        jac = jax.jacfwd(lambda v: coupling.inverse(params, v, c, scale_bound=1.5)[0])(x)
        return z, back, log_det, log_det_fwd, jnp.linalg.slogdet(jac)[1]

    zs = []
    for k in range(3):
        z, back, log_det, log_det_fwd, want = check(jax.nn.one_hot(k, 3))
        np.testing.assert_allclose(back, x, atol=1e-10)
        np.testing.assert_allclose(log_det_fwd, -log_det, atol=1e-10)
        np.testing.assert_allclose(log_det, want, atol=1e-10)
        assert abs(float(log_det)) > 1e-3  # random parameters: not the identity
        zs.append(np.asarray(z))
    assert np.max(np.abs(zs[0] - zs[1])) > 1e-3  # the code matters: states map x differently


def test_coupling_log_scale_is_bounded(x64):
    params = coupling.init_couplings(jax.random.PRNGKey(0), 2, 0, 1, 4, 1)
    params = randomized(params, jax.random.PRNGKey(1), scale=50.0)
    _, log_det = jax.jit(coupling.inverse, static_argnums=(3,))(params, jnp.array([3.0, -2.0]), jnp.zeros(0), 0.7)
    assert abs(float(log_det)) <= 0.7 + 1e-12


@pytest.mark.parametrize("dim, base", [(1, "gaussian_init"), (3, "gaussian_init"), (3, "standard")])
def test_state_flow_round_trip_and_log_det(x64, dim, base):
    cfg, params = random_flow(jax.random.PRNGKey(dim), dim, base=base)
    x = jnp.linspace(-1.0, 1.5, dim)

    @jax.jit
    def check(c):
        z, log_det = flow.state_inverse(cfg, params, x, c)
        jac = jax.jacfwd(lambda v: flow.state_inverse(cfg, params, v, c)[0])(x)
        return flow.state_forward(cfg, params, z, c), log_det, jnp.linalg.slogdet(jac)[1], base_distributions.standard_normal_log_prob(z) + log_det

    lp = np.asarray(jax.jit(lambda v: flow.log_prob(cfg, params, v))(x[None])[0])
    for k in range(3):
        back, log_det, want, lp_k = check(jax.nn.one_hot(k, 3))
        np.testing.assert_allclose(back, x, atol=1e-9)
        np.testing.assert_allclose(log_det, want, atol=1e-9)
        np.testing.assert_allclose(lp[k], lp_k, atol=1e-10)


@pytest.mark.parametrize("base", ["gaussian_init", "standard"])
def test_each_state_density_integrates_to_one_and_sampling_agrees(x64, base):
    cfg, params = random_flow(jax.random.PRNGKey(7), 2, base=base)
    grid, dens, cell = grid_density(lambda v: flow.log_prob(cfg, params, v), 12, 481)  # dens (G, K)
    np.testing.assert_allclose(dens.sum(0) * cell, 1.0, atol=5e-3)
    grid_means = (dens * cell).T @ grid  # (K, 2)
    states = jnp.repeat(jnp.arange(3), 20000)
    draws = np.asarray(jax.jit(lambda k, s: flow.sample(cfg, params, k, s))(jax.random.PRNGKey(3), states)).reshape(3, 20000, 2)
    np.testing.assert_allclose(draws.mean(1), grid_means, atol=0.08)
    assert np.std(np.asarray(grid_means)[:, 0]) > 0.05  # the states differ


def test_float32_log_prob_matches_float64():
    with jax.enable_x64(True):
        cfg, p64 = random_flow(jax.random.PRNGKey(2), 3)
        x64_ = jax.random.normal(jax.random.PRNGKey(5), (50, 3))
        lp = jax.jit(lambda p, v: flow.log_prob(cfg, p, v))
        want = np.asarray(lp(p64, x64_))
    p32 = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), p64)
    got = np.asarray(lp(p32, jnp.asarray(x64_, jnp.float32)))
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)


# ------------------------------------------------------------------- Gaussian limits


def _random_gaussian_hmm(rng, k=3, d=2):
    init = rng.dirichlet(np.ones(k))
    trans = rng.dirichlet(np.ones(k) * 2, size=k) + 2 * np.eye(k)
    trans /= trans.sum(1, keepdims=True)
    a = rng.normal(size=(k, d, d)) * 0.5
    return init, trans, rng.normal(scale=2, size=(k, d)), a @ np.swapaxes(a, 1, 2) + 0.2 * np.eye(d)


def test_zero_layers_standard_base_is_a_unit_gaussian_hmm(x64, rng):
    init, trans, _, _ = _random_gaussian_hmm(rng)
    gauss = cj.gaussian_hmm(init, trans, np.zeros((3, 2)), np.broadcast_to(np.eye(2), (3, 2, 2)))
    cfg = cj.CFlowHMMConfig(num_states=3, num_layers=0, base="standard")
    params = flow.init_params(cfg, jax.random.PRNGKey(0), jnp.zeros((3, 2)), jnp.eye(3))
    model = gauss.replace(config=cfg, emission=params)
    seqs = [rng.normal(size=(n, 2)) for n in (5, 2, 7)]
    np.testing.assert_allclose(cj.log_likelihood(model, seqs), cj.log_likelihood(gauss, seqs), rtol=1e-10)
    np.testing.assert_allclose(cj.posteriors(model, seqs), cj.posteriors(gauss, seqs), atol=1e-10)


@pytest.mark.parametrize("num_layers", [0, 3])
def test_from_gaussian_hmm_equals_the_gaussian_hmm(x64, rng, num_layers):
    gauss = cj.gaussian_hmm(*_random_gaussian_hmm(rng), end_probs=[0.2, 0.3, 0.5])
    model = flow_start.from_gaussian_hmm(cj.CFlowHMMConfig(num_states=3, num_layers=num_layers), gauss, jax.random.PRNGKey(0))
    seqs = [rng.normal(scale=2, size=(n, 2)) for n in (6, 3)]
    for fn in (cj.log_likelihood, cj.terminal_probability, cj.posteriors):
        np.testing.assert_allclose(fn(model, seqs), fn(gauss, seqs), rtol=1e-9, atol=1e-12)
    with pytest.raises(ValueError, match="states"):
        flow_start.from_gaussian_hmm(cj.CFlowHMMConfig(num_states=4), gauss)


def test_init_params_is_the_gaussian_hmm_initial_model(rng):
    seqs = shapes_hmm(rng, 10)
    demos = cj.Demos.from_sequences(seqs)
    shift, scale = em.fit_standardizer(demos)
    z = em._standardized(demos.x, shift, scale, demos.mask)
    key = jax.random.PRNGKey(0)
    g0 = em.initial_model(cj.GaussianHMMConfig(num_states=3), key, z, demos.lengths, shift, scale)
    f0 = em.initial_model(cj.CFlowHMMConfig(num_states=3, **SMALL), key, z, demos.lengths, shift, scale)
    np.testing.assert_allclose(cj.log_likelihood(f0, demos), cj.log_likelihood(g0, demos), rtol=1e-5)


# -------------------------------------------------------------------------------- EM


@pytest.fixture(scope="module")
def shapes_data():
    rng = np.random.default_rng(1)
    return shapes_hmm(rng, 30), shapes_hmm(rng, 200)


def test_flow_beats_gaussian_on_non_gaussian_emissions(shapes_data):
    """Banana / ring emissions: held-out log-likelihood per keyframe, same K = 3."""
    train, test = shapes_data
    per_keyframe = lambda m: float(np.sum(np.asarray(cj.log_likelihood(m, test)))) / sum(len(s) for s in test)
    gauss = cj.fit(cj.GaussianHMMConfig(num_states=3), train, key=jax.random.PRNGKey(0))
    model = cj.fit(cj.CFlowHMMConfig(num_states=3, **SMALL), train, key=jax.random.PRNGKey(0))
    trace = np.asarray(model.info.trace)
    n = int(model.info.iterations)
    assert np.all(np.isfinite(trace[:n])) and np.all(np.isnan(trace[n:]))
    assert trace[n - 1] > trace[0] + 3.0  # EM improves the training log-likelihood
    assert np.mean(trace[n - 5 : n]) > np.mean(trace[:5])
    assert per_keyframe(model) > per_keyframe(gauss) + 0.3, (per_keyframe(model), per_keyframe(gauss))


def test_gaussian_initialised_flow_starts_at_the_gaussian_hmm(shapes_data):
    train, _ = shapes_data
    cfg = cj.CFlowHMMConfig(num_states=3, **SMALL)
    gauss = cj.fit(cj.GaussianHMMConfig(num_states=3), train, key=jax.random.PRNGKey(0))
    model = cj.fit(cfg, train, key=jax.random.PRNGKey(1), init_model=flow_start.from_gaussian_hmm(cfg, gauss, jax.random.PRNGKey(2)))
    gauss_ll = float(np.mean(np.asarray(cj.log_likelihood(gauss, train))))
    np.testing.assert_allclose(float(model.info.trace[0]), gauss_ll, rtol=1e-5)
    assert float(np.mean(np.asarray(cj.log_likelihood(model, train)))) > gauss_ll
    # fit_from_gaussian does the same in one call.
    again = flow_start.fit_from_gaussian(cfg, train, key=jax.random.PRNGKey(0))
    assert np.isfinite(float(again.info.trace[0]))


# ------------------------------------------------------------------- never NaN


def test_tiny_data_with_many_states_stays_finite(rng):
    seqs = [rng.normal(size=(4, 3)) for _ in range(3)]
    model = cj.fit(cj.CFlowHMMConfig(num_states=9, base="standard", **SMALL), seqs, key=jax.random.PRNGKey(0))
    assert all_finite(model)
    assert np.all(np.isfinite(np.asarray(cj.log_likelihood(model, seqs))))
    assert np.all(np.isfinite(np.asarray(model.info.trace)[: int(model.info.iterations)]))


def test_badly_scaled_constant_and_coinciding_features_stay_finite(rng):
    """Values near 1e4, a constant column, and every demo ending at the same point (LASA)."""
    seqs = badly_scaled_sequences(rng)
    # No input noise: nothing but the scale bounds keeps the coinciding state finite.
    model = cj.fit(cj.CFlowHMMConfig(num_states=3, input_noise=0.0, **SMALL), seqs, key=jax.random.PRNGKey(0))
    assert all_finite(model)
    ll = np.asarray(cj.log_likelihood(model, seqs))
    assert np.all(np.isfinite(ll)), ll


# ------------------------------------------------------------------- public functions


def test_public_functions_work_for_cflowhmm(shapes_data):
    train, test = shapes_data
    model = cj.fit(cj.CFlowHMMConfig(num_states=3, **SMALL), train, key=jax.random.PRNGKey(0))
    demos = cj.Demos.from_sequences(test[:5])
    ll = np.asarray(cj.log_likelihood(model, demos))
    post = np.asarray(cj.posteriors(model, demos))
    path = np.asarray(cj.viterbi(model, demos))
    term = np.asarray(cj.terminal_probability(model, demos))
    lengths = np.asarray(demos.lengths)
    assert ll.shape == (5,) and np.all(np.isfinite(ll))
    for r, n in enumerate(lengths):
        np.testing.assert_allclose(post[r, :n].sum(-1), 1.0, atol=1e-5)
        assert np.all(path[r, :n] >= 0) and np.all(path[r, n:] == -1)
    assert np.all((term >= 0) & (term <= 1 + 1e-6))
    # The banana -> ring -> banana order is recovered: Viterbi paths never go backwards.
    assert all(np.all(np.diff(path[r, :n]) >= 0) for r, n in enumerate(lengths))
    sampled, states = cj.sample(model, jax.random.PRNGKey(1), 4, 6)
    assert sampled.x.shape == (4, 6, 2) and states.shape == (4, 6)
    assert np.all(np.isfinite(np.asarray(sampled.x)))
    # Samples come out in data units, near the training data (x in [-6, 6]).
    assert np.all(np.abs(np.asarray(sampled.x)) < 20)


def test_bad_config_raises_value_error():
    with pytest.raises(ValueError, match="base"):
        cj.CFlowHMMConfig(num_states=3, base="laplace")
    with pytest.raises(ValueError, match="num_layers"):
        cj.CFlowHMMConfig(num_states=3, num_layers=-1)
    with pytest.raises(ValueError, match="scale_bound"):
        cj.CFlowHMMConfig(num_states=3, scale_bound=0.0)
    with pytest.raises(ValueError, match="activation"):
        cj.CFlowHMMConfig(num_states=3, activation="sine")
