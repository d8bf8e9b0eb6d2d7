"""Capacity as traced values, the zero-capacity (Gaussian) end, and capacity chosen on held-out demos."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cflow_jax as cj
from conftest import SMALL_FLOW, shapes_hmm
from cflow_jax import em
from cflow_jax.emissions import flow
from cflow_jax.emissions.flow_capacity import DEFAULT_LEVELS, capacity_from_level
from cflow_jax.emissions.gaussian import gaussian_log_prob
from cflow_jax.fitting import capacity
from cflow_jax.fitting import training

AUTO = {**SMALL_FLOW, "capacity": "auto", "max_iters": 15}
LEVELS = ((0.0, 0.0, 1.0, 1e-2), (1.0, 0.2, 1.0, 1e-2))


def _random_couplings(params, seed):
    rng = np.random.default_rng(seed)
    return params.replace(couplings=jax.tree_util.tree_map(lambda a: jnp.asarray(0.5 * rng.normal(size=a.shape), a.dtype), params.couplings))


def test_gate_zero_is_the_affine_gaussian_whatever_the_coupling_weights(x64, rng):
    cfg = cj.CFlowHMMConfig(num_states=3, num_layers=3, hidden_width=8)
    x = jnp.asarray(rng.normal(size=(30, 2)))
    w = jax.nn.one_hot(jnp.arange(30) % 3, 3, dtype=x.dtype)
    params = _random_couplings(flow.init_params(cfg, jax.random.PRNGKey(0), x, w), 1)
    gated = params.replace(capacity=capacity_from_level((0.0, 0.1, 1.0, 0.01), x.dtype))
    prec, _ = flow.precision_factors(cfg, params.affine)
    trils = jnp.linalg.inv(prec)
    want = gaussian_log_prob(params.affine.means, trils, x)
    np.testing.assert_allclose(flow.log_prob(cfg, gated, x), want, rtol=1e-12, atol=1e-12)
    # ...while the same weights with gate 1 give another density (the control arm).
    assert np.max(np.abs(np.asarray(flow.log_prob(cfg, params, x)) - np.asarray(want))) > 1e-2


def test_a_gate_zero_fit_is_the_gaussian_hmm_fit(x64, rng):
    seqs = shapes_hmm(rng, 10)
    em_settings = dict(max_iters=25, tol=1e-6, window=1, patience=1)
    gauss = cj.fit(cj.GaussianHMMConfig(num_states=3, **em_settings), seqs, key=jax.random.PRNGKey(0))
    cfg = cj.CFlowHMMConfig(num_states=3, flow_gate=0.0, **{**SMALL_FLOW, **em_settings})
    zero = cj.fit(cfg, seqs, key=jax.random.PRNGKey(0))
    np.testing.assert_allclose(cj.log_likelihood(zero, seqs), cj.log_likelihood(gauss, seqs), rtol=1e-8)
    np.testing.assert_allclose(np.asarray(zero.info.trace), np.asarray(gauss.info.trace), rtol=1e-8)
    assert int(zero.info.iterations) == int(gauss.info.iterations)


def test_zero_sequence_weights_equal_leaving_the_sequences_out(x64, rng):
    seqs = shapes_hmm(rng, 6)
    demos = cj.Demos.from_sequences(seqs)
    model = cj.fit(cj.GaussianHMMConfig(num_states=3, max_iters=3), demos)
    z = em._standardized(demos.x, model.shift, model.scale, demos.mask)
    keep = np.array([1, 0, 1, 1, 0, 1], bool)
    full = em.e_step(model, z, demos.lengths, jnp.asarray(keep, z.dtype))
    sub = em.e_step(model, z[keep], demos.lengths[keep])
    np.testing.assert_allclose(full.mean_log_likelihood, sub.mean_log_likelihood, rtol=1e-12)
    np.testing.assert_allclose(full.transition_counts, sub.transition_counts, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(full.smoothed[keep], sub.smoothed, atol=1e-14)
    assert np.all(np.asarray(full.smoothed[~keep]) == 0)


def test_auto_capacity_chooses_by_held_out_demos_and_refits_the_choice(x64, rng):
    seqs = shapes_hmm(rng, 6)
    groups = np.repeat([0, 1, 2], 2)
    cfg = cj.CFlowHMMConfig(num_states=3, capacity_levels=LEVELS, capacity_patience=2, **AUTO)
    model = cj.fit(cfg, seqs, key=jax.random.PRNGKey(3), groups=groups)
    sel = model.info.capacity
    assert sel.num_folds == 3 and np.asarray(sel.held_out).shape == (2,)
    assert int(sel.chosen) == int(np.argmax(np.asarray(sel.held_out)))
    assert model.config.capacity == "fixed"
    level = LEVELS[int(sel.chosen)]
    assert (model.config.flow_gate, model.config.input_noise, model.config.scale_bound) == level[:3]
    # The returned model is cj.fit of the chosen level.
    again = cj.fit(model.config, seqs, key=jax.random.PRNGKey(3))
    np.testing.assert_allclose(cj.log_likelihood(model, seqs), cj.log_likelihood(again, seqs), rtol=1e-6)
    # Reproducible under the key, and a level's held-out score is that of cj.fit of the level
    # on the other folds' demos, scored on the fold's.
    twice = cj.fit(cfg, seqs, key=jax.random.PRNGKey(3), groups=groups)
    np.testing.assert_array_equal(np.asarray(twice.info.capacity.held_out), np.asarray(sel.held_out))
    demos = cj.Demos.from_sequences(seqs)
    flow_level = cfg.replace(capacity="fixed", **capacity.level_config(cfg, LEVELS[1]))
    total = sum(
        float(np.sum(np.asarray(cj.log_likelihood(cj.fit(flow_level, demos[groups != f], key=jax.random.PRNGKey(3)), demos[groups == f]))))
        for f in range(3)
    )
    np.testing.assert_allclose(sel.held_out[1], total / np.sum(np.asarray(demos.lengths)), rtol=1e-6)


def test_fold_fits_are_fits_of_the_chosen_level_on_the_other_folds(x64, rng):
    """A fold member (weights 0 on the fold, the standardisation and input noise of its own
    sequences) is cj.fit of the chosen level on the other folds' demos, and is found by them."""
    demos = cj.Demos.from_sequences(shapes_hmm(rng, 6))
    groups = np.array([4, 4, 9, 9, 2, 2])
    cfg = cj.CFlowHMMConfig(num_states=3, capacity_levels=((1.0, 0.2, 1.0, 1e-2),), **AUTO)
    model = cj.fit(cfg, demos, key=jax.random.PRNGKey(5), groups=groups)
    fits = model.info.capacity.fold_fits
    folds = capacity.demo_folds(len(demos), groups, cfg.capacity_folds)
    assert len(fits.models) == 3
    for f in range(3):
        train = demos[np.flatnonzero(folds != f)]
        shared = fits.lookup(model.config, train, jax.random.PRNGKey(5))
        alone = cj.fit(model.config, train, key=jax.random.PRNGKey(5))
        assert shared.config == alone.config and int(shared.info.iterations) == int(alone.info.iterations)
        np.testing.assert_allclose(cj.log_likelihood(shared, demos), cj.log_likelihood(alone, demos), rtol=1e-7)
        np.testing.assert_allclose(np.asarray(shared.shift), np.asarray(alone.shift), rtol=1e-12)
    # A start that draws over the batch's points keeps no fold fits (its members are not such fits).
    assert capacity.fold_members_are_fits(cfg)
    assert not capacity.fold_members_are_fits(cfg.replace(init="kmeans"))
    assert not capacity.fold_members_are_fits(cfg.replace(base_components=2))
    # Another key, config or training set finds nothing.
    train = demos[np.flatnonzero(folds != 0)]
    assert fits.lookup(model.config, train, jax.random.PRNGKey(6)) is None
    assert fits.lookup(model.config.replace(input_noise=0.3), train, jax.random.PRNGKey(5)) is None
    assert fits.lookup(model.config, demos[np.flatnonzero(folds != 0)[1:]], jax.random.PRNGKey(5)) is None


def test_a_level_is_clearly_worse_only_beyond_the_noise_of_the_sequences():
    best = np.array([-10.0, -12.0, -11.0, -9.0])
    assert capacity.clearly_worse(best - 5.0, best)  # every sequence far below: overfitting
    noisy = best + np.array([0.8, -1.0, 0.9, -0.9])  # below in sum (-0.2), within the noise
    assert noisy.sum() < best.sum() and not capacity.clearly_worse(noisy, best)
    assert capacity.clearly_worse(np.array([-10.0, -np.inf, -11.0, -9.0]), best)
    assert not capacity.clearly_worse(best + 0.1, best)  # better is never worse


def test_the_search_stops_at_the_first_clearly_worse_level(rng, monkeypatch):
    demos = cj.Demos.from_sequences(shapes_hmm(rng, 4))
    groups = [0, 0, 1, 1]
    levels = ((0.0, 0.0, 1.0, 1e-2), (1.0, 0.0, 5.0, 0.0), (1.0, 0.2, 1.0, 1e-2))  # the middle one overfits
    full = cj.fit(cj.CFlowHMMConfig(num_states=3, capacity_levels=levels, capacity_patience=3, **AUTO), demos, groups=groups)
    curve = np.asarray(full.info.capacity.held_out)
    assert np.all(np.isfinite(curve))
    verdicts = []
    real = capacity.clearly_worse
    monkeypatch.setattr(capacity, "clearly_worse", lambda level, best: verdicts.append(real(level, best)) or verdicts[-1])
    early = cj.fit(cj.CFlowHMMConfig(num_states=3, capacity_levels=levels, **AUTO), demos, groups=groups)
    got = np.asarray(early.info.capacity.held_out)
    fitted = int(np.sum(np.isfinite(got)))
    np.testing.assert_array_equal(got[:fitted], curve[:fitted])  # the same fits, in order
    assert np.all(np.isnan(got[fitted:]))
    # It went on past every level within the noise and stopped at the first clearly worse one.
    assert not any(verdicts[:-1]) and verdicts[-1] and fitted < 3, (verdicts, curve)
    assert int(early.info.capacity.chosen) == int(np.argmax(curve[:fitted]))


def test_vmap_and_loop_strategies_agree(rng):
    seqs = cj.Demos.from_sequences(shapes_hmm(rng, 4))
    cfg = cj.CFlowHMMConfig(num_states=3, capacity_levels=LEVELS, **AUTO)
    a = capacity.fit_auto_capacity(cfg, seqs, jax.random.PRNGKey(0), strategy="loop")
    b = capacity.fit_auto_capacity(cfg, seqs, jax.random.PRNGKey(0), strategy="vmap")
    np.testing.assert_allclose(np.asarray(a.info.capacity.held_out), np.asarray(b.info.capacity.held_out), rtol=1e-4)
    with pytest.raises(ValueError, match="strategy"):
        capacity.fit_auto_capacity(cfg, seqs, jax.random.PRNGKey(0), strategy="threads")


def test_sweep_members_choose_their_capacity_as_fit_does(x64, rng):
    seqs = shapes_hmm(rng, 4)
    held = shapes_hmm(rng, 2)
    cfg = cj.CFlowHMMConfig(num_states=4, capacity_levels=LEVELS, **AUTO)
    res = cj.sweep(cfg, seqs, num_states=(3, 4), seeds=(0,), held_out=held)
    for i, k in enumerate((3, 4)):
        member = res.model(num_states=k, seed=0)
        alone = capacity.without_fold_fits(cj.fit(cfg.replace(num_states=k), seqs, key=jax.random.PRNGKey(0)))
        assert member.config == alone.config
        # the same search on the same data: the same model, bit for bit
        jax.tree_util.tree_map(np.testing.assert_array_equal, member, alone)
        np.testing.assert_allclose(float(res.held_out_log_likelihood[i, 0]), np.mean(np.asarray(cj.log_likelihood(alone, held))), rtol=1e-12)


def test_one_demonstration_warns_and_uses_the_config_level(rng):
    seqs = shapes_hmm(rng, 3)
    cfg = cj.CFlowHMMConfig(num_states=3, input_noise=0.2, **{**AUTO, "max_iters": 5})
    with pytest.warns(UserWarning, match="at least 2 demonstrations"):
        model = cj.fit(cfg, seqs, groups=[7, 7, 7])
    assert model.config.input_noise == 0.2 and model.info.capacity.num_folds == 1


def test_bad_capacity_input_says_what_to_pass(rng):
    seqs = shapes_hmm(rng, 3)
    cfg = cj.CFlowHMMConfig(num_states=3, **AUTO)
    with pytest.raises(ValueError, match="one demonstration id per sequence"):
        cj.fit(cfg, seqs, groups=[0, 1])
    with pytest.raises(ValueError, match="capacity must be"):
        cj.CFlowHMMConfig(num_states=3, capacity="large")
    with pytest.raises(ValueError, match="capacity level"):
        cj.CFlowHMMConfig(num_states=3, capacity_levels=((2.0, 0.1, 1.0, 0.0),))
    with pytest.raises(ValueError, match="flow_gate"):
        cj.CFlowHMMConfig(num_states=3, base="standard", flow_gate=0.0)
    with pytest.raises(ValueError, match="capacity_patience"):
        cj.CFlowHMMConfig(num_states=3, capacity_patience=0)
    with pytest.raises(ValueError, match="one demonstration id per sequence"):  # checked for every kind
        cj.fit(cj.GaussianHMMConfig(num_states=2), seqs, groups=[0, 1])
    assert cj.CFlowHMMConfig(num_states=3).capacity_levels == DEFAULT_LEVELS


def test_auto_model_saves_and_loads_with_its_selection(tmp_path, rng):
    seqs = shapes_hmm(rng, 4)
    cfg = cj.CFlowHMMConfig(num_states=3, capacity_levels=LEVELS, **AUTO)
    model = cj.fit(cfg, seqs, groups=[0, 0, 1, 1])
    assert model.info.capacity.fold_fits is not None
    cj.save(model, tmp_path / "m")
    back = cj.load(tmp_path / "m")
    assert back.config == model.config
    assert back.info.capacity.fold_fits is None  # not stored: a monitor of the loaded model refits them
    np.testing.assert_array_equal(np.asarray(back.info.capacity.held_out), np.asarray(model.info.capacity.held_out))
    np.testing.assert_allclose(cj.log_likelihood(back, seqs), cj.log_likelihood(model, seqs), rtol=1e-6)


def test_a_monitor_of_the_searched_folds_uses_the_fold_fits_and_equals_refitting(x64, rng, monkeypatch):
    pos = cj.Demos.from_sequences(shapes_hmm(rng, 4))
    neg = cj.Demos.from_sequences(shapes_hmm(rng, 3, noise=0.6))
    pos_ids, neg_ids = np.array([0, 0, 1, 1]), np.array([0, 1, 1])
    cfg = cj.CFlowHMMConfig(num_states=3, capacity_levels=LEVELS, **AUTO)
    model = cj.fit(cfg, pos, key=jax.random.PRNGKey(1), groups=pos_ids)
    fits = []
    real_fit = training.fit
    monkeypatch.setattr(training, "fit", lambda *a, **k: fits.append(a) or real_fit(*a, **k))
    # A feature set without a near-miss model: every fit counted is a fold of the goal model.
    kwargs = dict(groups=(pos_ids, neg_ids), key=jax.random.PRNGKey(1), feature_set="goal_dims")
    shared = cj.fit_monitor(model, pos, neg, **kwargs)
    assert not fits  # every fold model came from the capacity search
    refit = cj.fit_monitor(capacity.without_fold_fits(model), pos, neg, **kwargs)
    assert len(fits) == 2
    np.testing.assert_allclose(np.asarray(shared.info.features), np.asarray(refit.info.features), rtol=1e-6, atol=1e-8)
    test = cj.Demos.from_sequences(shapes_hmm(rng, 6, noise=0.4))
    np.testing.assert_array_equal(np.asarray(shared.predict(test)), np.asarray(refit.predict(test)))
    # Another key refits every fold.
    cj.fit_monitor(model, pos, neg, **{**kwargs, "key": jax.random.PRNGKey(2)})
    assert len(fits) == 4


@pytest.mark.filterwarnings("ignore::cflow_jax.FewDemonstrationsWarning")  # a fold's negatives are one sequence
def test_a_contrast_monitors_near_miss_models_are_fits_run_on_the_searchs_program(x64, rng, monkeypatch):
    """The near-miss models of the chosen level (all negatives, and each fold's) are members of the
    search's compiled program (fewer, shorter negatives padded to the positives' batch: no
    compilation) and equal ``cj.fit`` of that level on those negatives."""
    from cflow_jax.fitting import subset_fits
    from cflow_jax.model.hmm import scoring_model

    pos = cj.Demos.from_sequences(shapes_hmm(rng, 4))
    # fewer and shorter negatives than positives: padded into the positives' batch shape
    neg = cj.Demos.from_sequences([s[:0:-1] + rng.normal(scale=0.5, size=(len(s) - 1, 2)) for s in pos.to_sequences()[:3]])
    assert len(neg) < len(pos) and neg.x.shape[1] < pos.x.shape[1]
    pos_ids, neg_ids = np.array([0, 0, 1, 1]), np.array([0, 1, 0])
    model = cj.fit(cj.CFlowHMMConfig(num_states=3, capacity_levels=LEVELS, **AUTO), pos, key=jax.random.PRNGKey(1), groups=pos_ids)
    assert subset_fits.runs_as_members(model.config)
    compiled = capacity._member_jit._cache_size()
    fits = []
    real_fit = training.fit
    monkeypatch.setattr(training, "fit", lambda *a, **k: fits.append(a) or real_fit(*a, **k))
    mon = cj.fit_monitor(model, pos, neg, groups=(pos_ids, neg_ids), key=jax.random.PRNGKey(1), feature_set="contrast")
    assert not fits and capacity._member_jit._cache_size() == compiled  # no cj.fit, no new program
    monkeypatch.undo()
    negatives = [mon.reference.negative] + [r.negative for r in mon.fold_reference]
    subsets = [np.ones(3, bool), neg_ids != 0, neg_ids != 1]
    for got, subset in zip(negatives, subsets):
        want = scoring_model(cj.fit(model.config, neg[np.flatnonzero(subset)], key=jax.random.PRNGKey(1)))
        assert got.config == want.config
        np.testing.assert_allclose(np.asarray(cj.log_likelihood(got, neg)), np.asarray(cj.log_likelihood(want, neg)), rtol=1e-7)
    with pytest.raises(ValueError, match="non-empty"):
        subset_fits.fit_subsets(model.config, neg, [np.zeros(3, bool)], 0)


@pytest.mark.filterwarnings("ignore::cflow_jax.FewDemonstrationsWarning")
def test_subset_fits_of_a_mixture_run_side_by_side_one_compilation_per_shape_and_equal_cj_fit(rng, monkeypatch):
    """A config whose start draws over the batch (GenHMM-2) is fitted by ``cj.fit`` per subset,
    in threads: results in subset order and equal to the fits made one by one; no two fits of
    one data shape overlap in time (they would compile one program twice)."""
    import threading
    import time

    from cflow_jax.fitting import subset_fits

    sequences = shapes_hmm(rng, 5)
    demos = cj.Demos.from_sequences([s[: min(map(len, sequences))] for s in sequences])  # one length
    cfg = cj.GenHMMConfig(num_states=2, num_components=2, **{**SMALL_FLOW, "max_iters": 3})
    assert not subset_fits.runs_as_members(cfg)
    # two subsets of 4 sequences (one shape), one of 3, one of 5
    subsets = [np.array(m, bool) for m in ([1, 1, 1, 1, 0], [0, 1, 1, 1, 1], [1, 0, 1, 0, 1], [1, 1, 1, 1, 1])]
    alone = [cj.fit(cfg, demos[np.flatnonzero(s)], key=jax.random.PRNGKey(3)) for s in subsets]
    calls, real_fit = [], training.fit

    def recorded(config, part, key):
        start = time.perf_counter()
        out = real_fit(config, part, key)
        calls.append((tuple(part.x.shape), start, time.perf_counter(), threading.current_thread().name))
        return out

    monkeypatch.setattr(training, "fit", recorded)
    got = subset_fits.fit_subsets(cfg, demos, subsets, jax.random.PRNGKey(3))
    assert len(calls) == len(subsets)
    for a, b in zip(got, alone):
        np.testing.assert_allclose(np.asarray(cj.log_likelihood(a, demos)), np.asarray(cj.log_likelihood(b, demos)), rtol=1e-6)
    for i, (shape_i, start_i, end_i, _) in enumerate(calls):
        for shape_j, start_j, end_j, _ in calls[i + 1:]:
            assert shape_i != shape_j or end_i <= start_j or end_j <= start_i


def test_the_choice_says_what_it_chose_in_a_short_repr():
    from cflow_jax.emissions.flow_capacity import DEFAULT_LEVELS, describe_level
    from cflow_jax.fitting.capacity import CapacitySelection

    held = np.array([-3.2, -3.1, np.nan, np.nan])
    gaussian = CapacitySelection(levels=np.asarray(DEFAULT_LEVELS), held_out=held, chosen=np.int32(0), num_folds=3)
    assert gaussian.gaussian and "level 0 of 4, the flow is the identity: a Gaussian HMM" in repr(gaussian)
    assert "0: -3.20, 1: -3.10" in repr(gaussian) and "nan" not in repr(gaussian) and len(repr(gaussian)) < 300
    flow = gaussian.replace(chosen=np.int32(1))
    assert not flow.gaussian and describe_level(DEFAULT_LEVELS[1]) in flow.describe() and "RealNVP" in flow.describe()
    info = cj.FitInfo(iterations=np.int32(7), trace=np.full(500, np.nan), converged=np.bool_(True), capacity=flow)
    assert repr(info).startswith("FitInfo(7 EM iterations, criterion met; CapacitySelection(") and len(repr(info)) < 400


def test_progress_shows_the_levels_and_the_folds_and_changes_nothing(rng, capsys):
    from test_checkpoint import assert_same_tree

    seqs = cj.Demos.from_sequences(shapes_hmm(rng, 6), ids=np.repeat([0, 1, 2], 2))
    cfg = cj.CFlowHMMConfig(num_states=3, capacity_levels=LEVELS, capacity_patience=2, **AUTO)
    quiet = cj.fit(cfg, seqs, key=1)
    assert capsys.readouterr().err == ""
    shown = cj.fit(cfg, seqs, key=1, progress=True)
    err = capsys.readouterr().err
    assert "capacity search, 3 folds per level" in err and "2/2" in err and "held out" in err, err
    assert "the flow is the identity: a Gaussian HMM" in err  # level 0 named in words
    assert_same_tree(shown, quiet)  # the chosen level is the search's fit, not fitted again
    gauss = cj.fit(cj.GaussianHMMConfig(num_states=3), seqs)
    mon = cj.fit_monitor(gauss, seqs, seqs.reversed(), feature_set="thesis", progress=True)
    assert "cross-fit folds" in capsys.readouterr().err and mon.info.num_refits == 3


def test_a_level_clearly_worse_on_its_first_folds_is_raced_out_alike_by_both_strategies(rng, monkeypatch, tmp_path):
    demos = cj.Demos.from_sequences(shapes_hmm(rng, 15))  # 15 demonstrations: 5 folds, the first 2 hold out 6
    levels = ((0.0, 0.0, 1.0, 1e-2), (1.0, 0.2, 1.0, 1e-2))
    cfg = cj.CFlowHMMConfig(num_states=3, capacity_levels=levels, **AUTO)
    members = []
    real = capacity.fit_members

    def overfitting_level_1(base, key, mask, ms, *args, **kwargs):
        # every fit is real; level 1's held-out log-likelihoods are then lowered by 50 nats, so
        # that it is clearly worse than the Gaussian end on any demonstrations
        members.append(len(ms))
        out = real(base, key, mask, ms, *args, **kwargs)
        return [(m, ll - 50.0 * float(np.asarray(member[1])[0])) for (m, ll), member in zip(out, ms)]

    monkeypatch.setattr(capacity, "fit_members", overfitting_level_1)
    loop = capacity.fit_auto_capacity(cfg, demos, jax.random.PRNGKey(0), strategy="loop")
    sel = loop.info.capacity
    # level 1 fitted on folds 0 and 1 (beside level 0's all-demos refit), then stopped
    assert capacity.RACE_MIN_DEMOS <= 6 and members == [5, capacity.RACE_FOLDS + 1], members
    assert int(sel.chosen) == 0 and np.isnan(np.asarray(sel.held_out)[1])
    (level, folds_fitted, partial), = sel.raced
    assert (level, folds_fitted) == (1, capacity.RACE_FOLDS) and partial < float(np.asarray(sel.held_out)[0])
    assert "level 1 clearly worse on its first 2 folds" in sel.describe()
    # the same test on every fold fitted at once (vmap) decides alike
    full = capacity.fit_auto_capacity(cfg, demos, jax.random.PRNGKey(0), strategy="vmap").info.capacity
    assert full.raced[0][:2] == sel.raced[0][:2] and int(full.chosen) == 0
    np.testing.assert_allclose(full.raced[0][2], partial, rtol=1e-3)
    cj.save(loop, tmp_path / "m")  # a checkpoint keeps which level was raced out
    assert cj.load(tmp_path / "m").info.capacity.raced == sel.raced
    # with the demos grouped in threes the first two folds hold out 2 demonstrations: no race
    members.clear()
    grouped = capacity.fit_auto_capacity(cfg, demos, jax.random.PRNGKey(0), groups=np.arange(15) // 3, strategy="loop").info.capacity
    assert grouped.raced == () and np.all(np.isfinite(np.asarray(grouped.held_out))) and members == [5, 6]


def test_a_race_compares_whole_demonstrations_and_needs_enough_of_them():
    folds = np.repeat(np.arange(5), 4)  # 20 sequences, 4 per fold
    best = np.zeros(20)
    worse = best - 1.0
    worse[folds >= 2] = np.nan  # fitted on folds 0 and 1 only
    assert capacity.raced_out(worse, best, folds, np.arange(20), 2)  # 8 demonstrations, each far below
    assert capacity.can_race(folds, np.arange(20))
    assert not capacity.can_race(folds, np.arange(20) // 4)  # 2 demonstrations in the first folds: too few to tell
    noisy = best + np.where(np.arange(20) % 2 == 0, 1.0, -1.2)  # below in sum, within the noise
    noisy[folds >= 2] = np.nan
    assert not capacity.raced_out(noisy, best, folds, np.arange(20), 2)
