"""Documented promises of the public API, each held to what it says."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

import cflow_jax as cj
from cflow_jax import em
from cflow_jax.emissions import flow
from cflow_jax.fitting import flow_start
from conftest import SMALL_FLOW, shapes_hmm


def mean_ll(model, demos) -> float:
    return float(np.mean(np.asarray(cj.log_likelihood(model, demos))))


@pytest.fixture(scope="module")
def shapes():
    return shapes_hmm(np.random.default_rng(3), 12)


# ------------------------------------------------------------ fit_from_gaussian


def test_fit_from_gaussian_starts_at_the_gaussian_hmms_log_likelihood(x64, shapes):
    cfg = cj.CFlowHMMConfig(num_states=3, init="kmeans", **{**SMALL_FLOW, "max_iters": 3})
    key = jax.random.PRNGKey(5)
    model = flow_start.fit_from_gaussian(cfg, shapes, key)
    # the Gaussian HMM fit_from_gaussian fits: config's K, init, pseudo-count and covariance
    # settings, and the first of three keys split from key
    gauss_cfg = cj.GaussianHMMConfig(num_states=3, init="kmeans", pseudo_count=cfg.pseudo_count,
                                     min_covar=cfg.min_covar, covariance_prior=cfg.covariance_prior)
    gauss = cj.fit(gauss_cfg, shapes, jax.random.split(key, 3)[0])
    np.testing.assert_allclose(float(model.info.trace[0]), mean_ll(gauss, shapes), rtol=1e-7)
    # a Gaussian HMM from another k-means start is a different starting point
    other = cj.fit(gauss_cfg, shapes, jax.random.PRNGKey(6))
    assert abs(mean_ll(other, shapes) - float(model.info.trace[0])) > 1e-3
    assert mean_ll(model, shapes) > mean_ll(gauss, shapes)


# ------------------------------------------------------------ convergence criterion


def stop_by_hand(trace, tol, window, patience):
    """Iterations EM runs on this trace: the first i + 1 at which the change between
    consecutive window-long moving averages was below tol at the last `patience` iterations
    (each at least `window`), else len(trace)."""
    trace = np.asarray(trace, np.float64)
    below = []
    for i in range(len(trace)):
        ok = i >= window and abs(np.mean(trace[i - window + 1 : i + 1]) - np.mean(trace[i - window : i])) < tol
        below.append(ok)
        if len(below) >= patience and all(below[-patience:]):
            return i + 1
    return len(trace)


def stop_by_em(trace, tol, window, patience):
    """Iterations EM runs on this trace, with em._criterion and em.em_done: the trace is
    filled one value per iteration (NaN after), as the EM loop does."""
    cfg = cj.GaussianHMMConfig(num_states=1, max_iters=len(trace), tol=tol, window=window, patience=patience)
    filled = jnp.full(len(trace), jnp.nan, jnp.float64)
    streak = jnp.array(0, jnp.int32)
    i = 0
    state = em.EMState(jnp.array(0, jnp.int32), None, None, filled, streak, None)
    rule = em.stopping_rule(cfg, filled.dtype)
    while not bool(em.em_done(state, cfg, rule)):
        filled = filled.at[i].set(trace[i])
        streak = jnp.where(em._criterion(filled, jnp.array(i), rule), streak + 1, 0)
        i += 1
        state = state._replace(iteration=jnp.array(i, jnp.int32), trace=filled, streak=streak)
    return i


@settings(max_examples=60, deadline=None)
@given(
    steps=st.lists(st.sampled_from([0.0, 1e-4, 5e-3, 0.02, 0.5, -0.3, 2.0]), min_size=1, max_size=25),
    tol=st.sampled_from([1e-3, 1e-2, 0.1]),
    window=st.integers(1, 5),
    patience=st.integers(1, 4),
)
def test_em_stops_exactly_when_the_moving_average_change_stayed_below_tol(steps, tol, window, patience):
    trace = np.cumsum(np.concatenate([[-10.0], steps]))
    # A change of exactly tol is below it or not by rounding alone (the two sides sum in another order).
    changes = (trace[window:] - trace[:-window]) / window
    assume(np.all(np.abs(np.abs(changes) - tol) > 1e-9))
    with jax.enable_x64(True):
        n = stop_by_em(trace, tol, window, patience)
    assert n == stop_by_hand(trace, tol, window, patience)
    if n < len(trace):  # stopped by the criterion: never before window + patience iterations
        assert n >= window + patience


def test_a_flat_trace_stops_after_window_plus_patience_iterations(x64):
    for window, patience in [(1, 1), (3, 1), (1, 4), (5, 3)]:
        assert stop_by_em(np.zeros(20), 1e-3, window, patience) == window + patience


@pytest.mark.parametrize("window, patience, tol", [(1, 1, 1e-2), (3, 2, 1e-2), (2, 3, 1e-1)])
def test_a_real_fit_stops_where_the_criterion_says(x64, shapes, window, patience, tol):
    cfg = cj.GaussianHMMConfig(num_states=3, max_iters=60, tol=tol, window=window, patience=patience, init="kmeans")
    model = cj.fit(cfg, shapes, key=1)
    n = int(model.info.iterations)
    trace = np.asarray(model.info.trace)
    assert bool(model.info.converged) and n < cfg.max_iters
    assert n == stop_by_hand(trace[:n], tol, window, patience)
    assert np.all(np.isnan(trace[n:]))


def test_more_patience_never_stops_earlier(x64, shapes):
    cfg = cj.GaussianHMMConfig(num_states=3, max_iters=80, tol=1e-2, init="kmeans")
    one = cj.fit(cfg, shapes, key=2)
    three = cj.fit(cfg.replace(patience=3), shapes, key=2)
    n1, n3 = int(one.info.iterations), int(three.info.iterations)
    assert n3 >= n1 + 2  # the streak must go on two more iterations at least
    # the same EM until the earlier stop
    np.testing.assert_array_equal(np.asarray(one.info.trace)[:n1], np.asarray(three.info.trace)[:n1])


# ------------------------------------------------------------ sample_states, filtered_posteriors


@pytest.fixture(scope="module")
def left_to_right():
    """A 3-state left-to-right Gaussian HMM (zeros in its transitions) and 4 demos of lengths 2..6."""
    model = cj.gaussian_hmm(
        [0.8, 0.2, 0.0],
        [[0.6, 0.4, 0.0], [0.0, 0.7, 0.3], [0.0, 0.0, 1.0]],
        [[0.0, 0.0], [1.0, 0.5], [2.0, 0.0]],
        np.tile(0.5 * np.eye(2), (3, 1, 1)),
    )
    rng = np.random.default_rng(0)
    seqs = [np.linspace([0.0, 0.0], [2.0, 0.0], n) + 0.3 * rng.normal(size=(n, 2)) for n in (2, 6, 4, 3)]
    return model, cj.Demos.from_sequences(seqs)


def test_filtered_posteriors_shapes_padding_and_last_step(left_to_right):
    model, demos = left_to_right
    filtered = np.asarray(cj.filtered_posteriors(model, demos))
    smoothed = np.asarray(cj.posteriors(model, demos))
    lengths = np.asarray(demos.lengths)
    assert filtered.shape == smoothed.shape == (4, 6, 3)
    for r, n in enumerate(lengths):
        np.testing.assert_allclose(filtered[r, :n].sum(-1), 1.0, rtol=1e-5)
        # at the last step the filter has seen everything the smoother has
        np.testing.assert_allclose(filtered[r, n - 1], smoothed[r, n - 1], rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(filtered[r, n:], np.broadcast_to(filtered[r, n - 1], filtered[r, n:].shape))
        np.testing.assert_array_equal(smoothed[r, n:], 0.0)
        assert filtered[r, 0, 2] == 0.0  # state 2 cannot start
    # the filter at an earlier step differs from the smoother there (it has not seen the future)
    assert not np.allclose(filtered[1, 1], smoothed[1, 1], atol=1e-3)


def test_sample_states_draws_paths_from_the_posterior(left_to_right):
    model, demos = left_to_right
    copies = 400
    many = demos[np.tile(np.arange(4), copies)]
    paths = np.asarray(cj.sample_states(model, many, key=3))
    lengths = np.asarray(many.lengths)
    assert paths.shape == (4 * copies, 6) and paths.dtype == np.int32
    valid = np.arange(6)[None, :] < lengths[:, None]
    assert np.all(paths[~valid] == -1) and np.all((paths[valid] >= 0) & (paths[valid] < 3))
    smoothed = np.asarray(cj.posteriors(model, demos))
    trans = np.asarray(model.transition_matrix)
    for r in range(4):
        n = int(demos.lengths[r])
        own = paths[r::4, :n]
        # only states with nonzero posterior, only allowed moves
        assert np.all(smoothed[r, np.arange(n)[None, :], own] > 0)
        assert np.all(trans[own[:, :-1], own[:, 1:]] > 0)
        # and with the posterior's frequencies
        freq = np.stack([(own == k).mean(0) for k in range(3)], -1)
        np.testing.assert_allclose(freq, smoothed[r, :n], atol=0.08)
    # the key matters, and the same key gives the same draws
    np.testing.assert_array_equal(np.asarray(cj.sample_states(model, many, key=3)), paths)
    assert not np.array_equal(np.asarray(cj.sample_states(model, many, key=4)), paths)


# ------------------------------------------------------------ fine_tune of flow kinds


@pytest.mark.parametrize("config_cls", [cj.CFlowHMMConfig, cj.GenHMMConfig])
def test_fine_tune_of_a_flow_starts_from_the_source_and_improves_the_target(config_cls, shapes):
    source = cj.fit(config_cls(num_states=3, **SMALL_FLOW), shapes, key=0)
    target = [s + np.array([0.8, 0.5]) for s in shapes_hmm(np.random.default_rng(9), 4)]
    one = cj.fine_tune(source, target, key=1, max_iters=1)
    assert int(one.info.iterations) == 1
    np.testing.assert_allclose(float(one.info.trace[0]), mean_ll(source, target), rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(one.shift), np.asarray(source.shift))
    assert one.config == source.config.replace(max_iters=1)
    tuned = cj.fine_tune(source, target, key=1, max_iters=15)
    assert mean_ll(tuned, target) > mean_ll(source, target) + 1.0, (mean_ll(tuned, target), mean_ll(source, target))


# ------------------------------------------------------------ resuming a flow fit


def test_resumed_flow_fit_reaches_the_same_parameters(shapes, tmp_path, monkeypatch):
    from test_checkpoint import assert_same_tree, interrupt_after_saves

    cfg = cj.CFlowHMMConfig(num_states=3, **{**SMALL_FLOW, "max_iters": 12, "tol": 0.0})
    key = jax.random.PRNGKey(4)
    straight = cj.fit(cfg, shapes, key=key, checkpoint_path=tmp_path / "one", checkpoint_every=12)  # uninterrupted
    interrupt_after_saves(monkeypatch, 2)
    with pytest.raises(KeyboardInterrupt):
        cj.fit(cfg, shapes, key=key, checkpoint_path=tmp_path / "f", checkpoint_every=4)
    monkeypatch.undo()
    state = cj.load(tmp_path / "f")
    assert int(state.iteration) == 8
    # the optimiser state is saved: Adam's moments are not at their initial zeros
    moments = [np.asarray(leaf) for leaf in jax.tree_util.tree_leaves(state.opt_state) if np.ndim(leaf) > 0]
    assert moments and any(np.any(m != 0) for m in moments)
    resumed = cj.fit(cfg, shapes, key=jax.random.PRNGKey(99), checkpoint_path=tmp_path / "f", checkpoint_every=4, resume=True)
    assert int(resumed.info.iterations) == 12
    assert_same_tree(resumed, straight)


# ------------------------------------------------------------ progress bars


def test_progress_bar_changes_nothing_but_stderr(shapes, capsys):
    from test_checkpoint import assert_same_tree

    cfg = cj.GaussianHMMConfig(num_states=3, max_iters=15, init="kmeans")
    quiet = cj.fit(cfg, shapes, key=2)
    assert capsys.readouterr().err == ""
    shown = cj.fit(cfg, shapes, key=2, progress=True)
    err = capsys.readouterr().err
    assert f"/{cfg.max_iters}" in err and "%" in err, err
    assert_same_tree(shown, quiet)

    grid = dict(num_states=[2, 3], seeds=[0, 1])
    quiet = cj.sweep(cfg, shapes, **grid)
    assert capsys.readouterr().err == ""
    shown = cj.sweep(cfg, shapes, **grid, progress=True)
    assert "%" in capsys.readouterr().err
    for k in (2, 3):
        for s in (0, 1):
            assert_same_tree(shown.model(num_states=k, seed=s), quiet.model(num_states=k, seed=s))


# ------------------------------------------------------------ State Traversal from a sweep member


def test_state_traversal_from_a_sweep_member_equals_it_from_the_fit(x64, shapes):
    cfg = cj.GaussianHMMConfig(num_states=3, max_iters=30, init="kmeans")
    target = [s * np.array([1.0, -1.0]) + np.array([0.0, 0.7]) for s in shapes_hmm(np.random.default_rng(11), 3)]
    res = cj.sweep(cfg, shapes, num_states=[2, 3, 4], seeds=[0, 1])
    for k, s in [(3, 1), (2, 0)]:
        member = res.model(num_states=k, seed=s)
        fitted = cj.fit(cfg.replace(num_states=k), shapes, key=jax.random.PRNGKey(s))
        narrow = dict(key=0, coverage=0.99, covariance_floor=0.5)  # a narrower threshold: the mirrored skill needs new states
        from_member = cj.state_traversal_transfer(member, target, **narrow)
        from_fit = cj.state_traversal_transfer(fitted, target, **narrow)
        assert from_member.num_states == from_fit.num_states > k
        for name in ("log_initial", "log_transition", "log_end", "shift", "scale"):
            np.testing.assert_allclose(np.asarray(getattr(from_member, name)), np.asarray(getattr(from_fit, name)), rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(np.asarray(from_member.emission.means), np.asarray(from_fit.emission.means), rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(np.asarray(cj.log_likelihood(from_member, target)), np.asarray(cj.log_likelihood(from_fit, target)), rtol=1e-7)


# ------------------------------------------------------------ a monitor on a flow model


def test_cross_fitted_monitor_on_a_cflowhmm():
    from test_monitor import skill

    rng = np.random.default_rng(5)
    train, ids = skill(rng, [0, 1, 2, 3], per_demo=3)
    near_misses, nm_ids = skill(rng, [0, 1, 2, 3], per_demo=3, near_miss=True)
    test, _ = skill(rng, [4, 5], per_demo=3)
    test_nm, _ = skill(rng, [4, 5], per_demo=3, near_miss=True)
    cfg = cj.CFlowHMMConfig(num_states=3, **{**SMALL_FLOW, "max_iters": 10})
    model = cj.fit(cfg, train, key=0)
    mon = cj.fit_monitor(model, train, near_misses, groups=(ids, nm_ids), num_folds=2, key=jax.random.PRNGKey(0))
    assert mon.predict_with == "folds" and len(mon.fold_models) == 2 == mon.info.num_refits
    for fold_model in mon.fold_models:
        assert isinstance(fold_model.config, cj.CFlowHMMConfig) and fold_model.config == model.config
        assert isinstance(fold_model.emission, flow.CFlowParams)
    # fold f holds out the demo ids dealt to it (round robin): 0, 2 and 1, 3
    np.testing.assert_array_equal(np.asarray(mon.info.folds)[: len(train)], ids % 2)
    by_hand = cj.fit(cfg, train[np.flatnonzero(ids % 2 != 0)], key=jax.random.PRNGKey(0))
    np.testing.assert_allclose(np.asarray(cj.log_likelihood(mon.fold_models[0], test)), np.asarray(cj.log_likelihood(by_hand, test)), rtol=1e-5)
    both = test.concatenate(test_nm)
    predicted = np.asarray(mon.predict(both))
    assert predicted.shape == (len(both),) and predicted.dtype == bool
    assert np.asarray(mon.decision_function(both)).shape == (len(both),)
    np.testing.assert_array_equal(predicted, np.asarray(mon.predict(model, both)))
    # a near-miss stops at 50-80 % of the skill: the monitor tells most of them from successes
    truth = np.r_[np.ones(len(test), bool), np.zeros(len(test_nm), bool)]
    assert cj.metrics.macro_f1(truth, predicted) > 0.7
