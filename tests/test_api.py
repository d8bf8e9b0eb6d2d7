"""The public API in a user's hand: one array = one sequence, numpy integers, int keys,
hmmlearn's (X, lengths), emission parameters in data units, warnings for degenerate set-ups."""

import dataclasses
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cflow_jax as cj
from conftest import SMALL_FLOW


def scaled_sequences(rng, count=6, dim=2):
    """Ramps with an offset and a scale far from standardised units."""
    return [
        (rng.normal(size=(n, dim)) + np.linspace(0, 3, n)[:, None]) * np.array([50.0, 0.2])[:dim] + np.array([1e3, -7.0])[:dim]
        for n in rng.integers(5, 8, size=count)
    ]


@pytest.fixture(scope="module")
def seqs():
    return scaled_sequences(np.random.default_rng(3))


@pytest.fixture(scope="module")
def model(seqs):
    return cj.fit(cj.GaussianHMMConfig(num_states=3, max_iters=15), seqs)


# --------------------------------------------------------------------- one (T, D) array


def test_one_array_is_one_sequence_everywhere(model, seqs):
    x = seqs[0]
    one = cj.Demos.from_sequences(x)
    assert len(one) == 1 and one.x.shape == (1, len(x), 2)
    np.testing.assert_array_equal(np.asarray(cj.Demos.from_sequences(jnp.asarray(x)).x), np.asarray(one.x))
    ref = cj.Demos.from_sequences([x])
    for fn in (cj.log_likelihood, cj.posteriors, cj.viterbi, cj.terminal_probability, cj.filtered_posteriors, cj.monitor_features):
        np.testing.assert_array_equal(np.asarray(fn(model, x)), np.asarray(fn(model, ref)))
    mon = cj.fit_monitor(model, seqs, features="1d")
    assert np.asarray(mon.predict(model, x)).shape == (1,)
    np.testing.assert_array_equal(np.asarray(mon.predict(model, x)), np.asarray(mon.predict(model, ref)))


def test_fit_on_one_array_equals_fit_on_a_list_of_it(seqs):
    cfg = cj.GaussianHMMConfig(num_states=2, max_iters=5)
    x = np.concatenate(seqs)
    with pytest.warns(cj.FewDemonstrationsWarning):
        a = cj.fit(cfg, x)
    with pytest.warns(cj.FewDemonstrationsWarning):
        b = cj.fit(cfg, [x])
    np.testing.assert_array_equal(np.asarray(a.emission.means), np.asarray(b.emission.means))


def test_arrays_of_several_sequences_are_still_several(seqs):
    ragged = np.empty(len(seqs), dtype=object)
    ragged[:] = seqs
    assert len(cj.Demos.from_sequences(ragged)) == len(seqs)
    equal = np.stack([s[:5] for s in seqs])
    assert len(cj.Demos.from_sequences(equal)) == len(seqs)


def test_wrong_rank_arrays_say_what_to_pass():
    with pytest.raises(ValueError, match=r"x\[:, None\]"):
        cj.Demos.from_sequences(np.zeros(5))
    with pytest.raises(ValueError, match="shape \\(2, 2, 2, 2\\)"):
        cj.Demos.from_sequences(np.zeros((2, 2, 2, 2)))
    with pytest.raises(ValueError, match=r"np.asarray\(list\)"):
        cj.Demos.from_sequences([[1.0, 2.0], [3.0, 4.0]])


# --------------------------------------------------------------------- hmmlearn's (X, lengths)


def test_from_concatenated_equals_from_sequences(seqs):
    x = np.concatenate(seqs)
    lengths = [len(s) for s in seqs]
    a = cj.Demos.from_concatenated(x, lengths)
    b = cj.Demos.from_sequences(seqs)
    np.testing.assert_array_equal(np.asarray(a.x), np.asarray(b.x))
    np.testing.assert_array_equal(np.asarray(a.lengths), lengths)
    np.testing.assert_array_equal(np.asarray(cj.Demos.from_concatenated(x, np.asarray(lengths, np.int64)).x), np.asarray(b.x))
    assert len(cj.Demos.from_concatenated(x, len(x))) == 1


@pytest.mark.parametrize(
    "lengths, match",
    [([5, 5], "sum to 10 but x has 12 rows"), ([6, 7], "sum to 13"), ([12, 0], ">= 1"), ([6.5, 5.5], "integers"), ([], "non-empty")],
)
def test_from_concatenated_errors(lengths, match):
    with pytest.raises(ValueError, match=match):
        cj.Demos.from_concatenated(np.zeros((12, 2)), lengths)


def test_from_concatenated_rejects_a_flat_x():
    with pytest.raises(ValueError, match=r"\(N, D\).*x\[:, None\]"):
        cj.Demos.from_concatenated(np.zeros(12), [6, 6])


# --------------------------------------------------------------------- numpy integers


@pytest.mark.parametrize("np_int", [np.int64, np.int32, np.uint8])
def test_numpy_integers_in_configs(np_int):
    cfg = cj.GaussianHMMConfig(num_states=np_int(5), max_iters=np_int(7), window=np_int(1))
    assert cfg == cj.GaussianHMMConfig(num_states=5, max_iters=7) and hash(cfg) == hash(cj.GaussianHMMConfig(num_states=5, max_iters=7))
    assert type(cfg.num_states) is int and type(cfg.max_iters) is int
    flow = cj.CFlowHMMConfig(num_states=np_int(3), num_layers=np_int(2), base_components=np_int(2), m_step_steps=np_int(4))
    assert type(flow.base_components) is int and flow == cj.CFlowHMMConfig(num_states=3, num_layers=2, base_components=2, m_step_steps=4)
    gen = cj.GenHMMConfig(num_states=np_int(3), num_components=np_int(2))
    assert type(gen.num_components) is int
    assert cfg.replace(num_states=np_int(4)).num_states == 4


def test_non_integers_are_still_rejected():
    for bad in (3.0, True, "3", np.float64(3)):
        with pytest.raises(ValueError, match="num_states must be an integer"):
            cj.GaussianHMMConfig(num_states=bad)


def test_numpy_integers_in_functions(model, seqs, tmp_path):
    demos, states = cj.sample(model, 0, np.int64(3), np.int32(4))
    assert demos.x.shape == (3, 4, 2) and states.shape == (3, 4)
    with pytest.raises(ValueError, match="length must be an integer"):
        cj.sample(model, 0, 3, 4.5)
    res = cj.sweep(cj.GaussianHMMConfig(num_states=3, max_iters=3), seqs, num_states=np.arange(2, 4), seeds=np.array([0]))
    assert res.num_states == (2, 3) and all(type(k) is int for k in res.num_states)
    tuned = cj.fine_tune(model, seqs, max_iters=np.int64(2))
    assert tuned.config.max_iters == 2
    cj.save(cj.fit(cj.GaussianHMMConfig(num_states=np.int64(2), max_iters=np.int64(3)), seqs), tmp_path / "m")
    assert cj.load(tmp_path / "m").config.num_states == 2


# --------------------------------------------------------------------- int keys


def test_int_key_means_prngkey():
    rng = np.random.default_rng(0)
    seqs = [rng.normal(size=(6, 2)) for _ in range(6)]
    cfg = cj.GaussianHMMConfig(num_states=3, max_iters=4, init="kmeans")  # the start depends on the key
    a, b, c = cj.fit(cfg, seqs, key=5), cj.fit(cfg, seqs, key=jax.random.PRNGKey(5)), cj.fit(cfg, seqs, key=6)
    np.testing.assert_array_equal(np.asarray(a.emission.means), np.asarray(b.emission.means))
    assert not np.array_equal(np.asarray(a.emission.means), np.asarray(c.emission.means))
    assert np.array_equal(np.asarray(cj.fit(cfg, seqs, key=np.int64(5)).emission.means), np.asarray(a.emission.means))
    np.testing.assert_array_equal(np.asarray(cj.sample(a, 2, 2, 3)[0].x), np.asarray(cj.sample(a, jax.random.PRNGKey(2), 2, 3)[0].x))
    np.testing.assert_array_equal(np.asarray(cj.sample_states(a, seqs, 1)), np.asarray(cj.sample_states(a, seqs, jax.random.PRNGKey(1))))
    np.testing.assert_array_equal(
        np.asarray(cj.fine_tune(a, seqs, key=3, max_iters=2).emission.means),
        np.asarray(cj.fine_tune(a, seqs, key=jax.random.PRNGKey(3), max_iters=2).emission.means),
    )
    typed = cj.fit(cfg, seqs, key=jax.random.key(5))
    np.testing.assert_array_equal(np.asarray(typed.emission.means), np.asarray(a.emission.means))


def test_fit_monitor_takes_an_int_key(model, seqs):
    groups = (np.arange(len(seqs)), None)
    a = cj.fit_monitor(model, seqs, cross_fit=True, groups=groups, key=0, features="1d")
    b = cj.fit_monitor(model, seqs, cross_fit=True, groups=groups, key=jax.random.PRNGKey(0), features="1d")
    np.testing.assert_array_equal(np.asarray(a.info.features), np.asarray(b.info.features))


@pytest.mark.parametrize("bad", ["0", 1.5, None.__class__, jnp.zeros((2, 2), jnp.uint32), np.zeros(3, np.float32)])
def test_bad_keys_raise_a_clear_value_error(model, seqs, bad):
    with pytest.raises(ValueError, match="int seed"):
        cj.fit(cj.GaussianHMMConfig(num_states=2, max_iters=2), seqs, key=bad)
    with pytest.raises(ValueError, match="int seed"):
        cj.sample(model, bad, 2, 3)


# --------------------------------------------------------------------- emission parameters


def test_gaussian_emission_parameters_rebuild_the_model(x64, seqs):
    model = cj.fit(cj.GaussianHMMConfig(num_states=3, max_iters=10), seqs)
    p = cj.emission_parameters(model)
    assert p["kind"] == "gaussian" and p["means"].shape == (3, 2) and p["covariances"].shape == (3, 2, 2)
    # In data units: the means lie among the data, not near 0.
    x = np.concatenate(seqs)
    assert np.all(p["means"].min(0) >= x.min(0)) and np.all(p["means"].max(0) <= x.max(0))
    rebuilt = cj.gaussian_hmm(model.initial_probs, model.transition_matrix, p["means"], p["covariances"], model.end_probs)
    np.testing.assert_allclose(np.asarray(cj.log_likelihood(rebuilt, seqs)), np.asarray(cj.log_likelihood(model, seqs)), rtol=1e-10)


def test_cflow_affine_layer_in_data_units(x64, seqs):
    """With the couplings set to the identity, the affine layer's Gaussian is the whole emission."""
    cfg = cj.CFlowHMMConfig(num_states=3, **{**SMALL_FLOW, "max_iters": 4})
    model = cj.fit(cfg, seqs, key=0)
    c = model.emission.couplings
    identity = model.replace(emission=model.emission.replace(couplings=c._replace(w_out=jnp.zeros_like(c.w_out), b_out=jnp.zeros_like(c.b_out))))
    p = cj.emission_parameters(identity)
    assert p["kind"] == "cflow" and p["base"] == "gaussian_init" and set(p["couplings"]) == set(c._fields)
    assert p["couplings"]["w_in"].shape == c.w_in.shape
    rebuilt = cj.gaussian_hmm(model.initial_probs, model.transition_matrix, p["means"], p["covariances"], model.end_probs)
    np.testing.assert_allclose(np.asarray(cj.log_likelihood(rebuilt, seqs)), np.asarray(cj.log_likelihood(identity, seqs)), rtol=1e-9)
    # The trained couplings are not the identity: the parameters hold them as they are.
    assert np.any(cj.emission_parameters(model)["couplings"]["w_out"] != 0)


def test_cflow_from_a_gaussian_hmm_reports_the_gaussian_parameters(x64, seqs):
    from cflow_jax.fitting.flow_start import from_gaussian_hmm

    gauss = cj.fit(cj.GaussianHMMConfig(num_states=3, max_iters=10), seqs)
    flow = from_gaussian_hmm(cj.CFlowHMMConfig(num_states=3, **SMALL_FLOW), gauss, jax.random.PRNGKey(0))
    g, f = cj.emission_parameters(gauss), cj.emission_parameters(flow)
    np.testing.assert_allclose(f["means"], g["means"], rtol=1e-10)
    np.testing.assert_allclose(f["covariances"], g["covariances"], rtol=1e-8)


def test_mixture_base_standard_base_and_genhmm_parameters(seqs):
    mix = cj.fit(cj.CFlowHMMConfig(num_states=2, base_components=2, **{**SMALL_FLOW, "max_iters": 2}), seqs)
    p = cj.emission_parameters(mix)
    assert p["mixture"]["weights"].shape == (2, 2) and p["mixture"]["means"].shape == (2, 2, 2)
    np.testing.assert_allclose(p["mixture"]["weights"].sum(-1), 1.0, rtol=1e-6)
    assert np.all(p["mixture"]["scales"] > 0)
    standard = cj.fit(cj.CFlowHMMConfig(num_states=2, base="standard", **{**SMALL_FLOW, "max_iters": 2}), seqs)
    p = cj.emission_parameters(standard)
    assert p["base"] == "standard" and "means" not in p and "couplings" in p
    gen = cj.fit(cj.GenHMMConfig(num_states=2, num_components=3, **{**SMALL_FLOW, "max_iters": 2}), seqs)
    p = cj.emission_parameters(gen)
    assert p["kind"] == "genhmm" and p["weights"].shape == (2, 3)
    np.testing.assert_allclose(p["weights"].sum(-1), 1.0, rtol=1e-6)
    np.testing.assert_allclose(np.log(p["weights"]), np.asarray(gen.emission.log_weights), rtol=1e-5)
    assert p["flows"]["w_in"].shape[:2] == (2, 3)
    np.testing.assert_allclose(p["shift"], np.concatenate(seqs).mean(0), rtol=1e-5)


def test_emission_parameters_of_a_padded_sweep_member_keep_the_active_states(seqs):
    res = cj.sweep(cj.GaussianHMMConfig(num_states=3, max_iters=3), seqs, num_states=(2, 3), seeds=(0,))
    padded = res.padded_model(num_states=2, seed=0)
    assert padded.num_states == 3
    p, q = cj.emission_parameters(padded), cj.emission_parameters(res.model(num_states=2, seed=0))
    assert p["means"].shape == (2, 2)
    np.testing.assert_allclose(p["means"], q["means"], rtol=1e-6)


def test_emission_parameters_rejects_other_objects():
    with pytest.raises(ValueError, match="fitted HMM"):
        cj.emission_parameters({"means": 0})


# --------------------------------------------------------------------- degenerate set-ups warn


def test_segments_start_with_several_seeds_warns(seqs):
    cfg = cj.GaussianHMMConfig(num_states=2, max_iters=2)
    with pytest.warns(UserWarning, match="identical"):
        res = cj.sweep(cfg, seqs, num_states=(2,), seeds=(0, 1))
    # The warning is true: the members are the same.
    np.testing.assert_array_equal(np.asarray(res.models.emission.means[0, 0]), np.asarray(res.models.emission.means[0, 1]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cj.sweep(cfg, seqs, num_states=(2,), seeds=(0,))
        cj.sweep(dataclasses.replace(cfg, init="kmeans"), seqs, num_states=(2,), seeds=(0, 1))


def test_one_demo_fit_warns_and_two_do_not(seqs, model):
    cfg = cj.GaussianHMMConfig(num_states=2, max_iters=2)
    with pytest.warns(cj.FewDemonstrationsWarning, match="1 demonstration"):
        cj.fit(cfg, seqs[:1])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cj.fit(cfg, seqs[:2])
        cj.fine_tune(model, seqs[:1], max_iters=2)  # a start from a source model is not a fit from scratch


def test_non_finite_log_likelihood_stops_with_an_error_naming_the_iteration(model, seqs, tmp_path):
    bad = model.replace(emission=model.emission.replace(means=model.emission.means.at[0, 0].set(jnp.nan)))
    with pytest.raises(cj.FitError, match="iteration 0") as err:
        cj.fit(model.config, seqs, init_model=bad)
    assert err.value.iteration == 0 and isinstance(err.value, ValueError)
    with pytest.raises(cj.FitError, match="iteration 0"):
        cj.fit(model.config, seqs, init_model=bad, checkpoint_path=tmp_path / "c", checkpoint_every=5)
    with pytest.raises(cj.FitError):
        cj.fine_tune(bad, seqs)
