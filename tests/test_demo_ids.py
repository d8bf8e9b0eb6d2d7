"""Demonstration ids end to end: cj.fit, cj.sweep, cj.fit_monitor and the K-free monitor take
them from the Demos when ``groups`` is not given; groups are accepted for every kind; the fit's
key travels with the model (checkpoints too) and is the default key of a monitor's refits;
more states than any sequence's keyframes warns."""

import warnings

import jax
import numpy as np
import pytest

import cflow_jax as cj
from cflow_jax.monitor.defaults import DEFAULT_CROSS_FIT_SET
from conftest import SMALL_FLOW, shapes_hmm

GAUSS = cj.GaussianHMMConfig(num_states=3, max_iters=8)
AUTO = cj.CFlowHMMConfig(num_states=3, **{**SMALL_FLOW, "capacity": "auto", "max_iters": 8},
                         capacity_levels=((0.0, 0.0, 1.0, 1e-2), (1.0, 0.2, 1.0, 1e-2)))


@pytest.fixture(scope="module")
def demos():
    """Two keyframe draws of each of 4 demonstrations (ids d0..d3)."""
    seqs = shapes_hmm(np.random.default_rng(0), 8)
    return cj.Demos.from_sequences(seqs, ids=np.repeat([f"d{i}" for i in range(4)], 2))


@pytest.fixture(scope="module")
def model(demos):
    return cj.fit(GAUSS, demos, key=7)


def test_groups_are_accepted_for_every_kind_and_the_gaussian_hmm_has_no_use_for_them(demos, model):
    ids = np.repeat(np.arange(4), 2)
    with_groups = cj.fit(GAUSS, demos.with_ids(None), key=7, groups=ids)
    np.testing.assert_array_equal(np.asarray(with_groups.emission.means), np.asarray(model.emission.means))
    res = cj.sweep(GAUSS, demos, num_states=(2, 3), seeds=(0,), groups=ids)
    np.testing.assert_allclose(np.asarray(res.model(3, 0).emission.means), np.asarray(cj.fit(GAUSS, demos, key=0).emission.means), rtol=1e-5)
    with pytest.raises(ValueError, match=r"one demonstration id per sequence, shape \(8,\)"):
        cj.fit(GAUSS, demos, groups=ids[:3])


def test_a_capacity_search_holds_out_the_demos_ids_unless_groups_are_given(demos):
    by_ids = cj.fit(AUTO, demos, key=0)
    explicit = cj.fit(AUTO, demos.with_ids(None), key=0, groups=demos.ids)
    by_sequence = cj.fit(AUTO, demos.with_ids(None), key=0)
    assert by_ids.info.capacity.num_folds == 4 == explicit.info.capacity.num_folds  # the 4 demonstrations
    assert by_sequence.info.capacity.num_folds == min(8, AUTO.capacity_folds)  # every sequence its own
    np.testing.assert_array_equal(np.asarray(by_ids.info.capacity.held_out), np.asarray(explicit.info.capacity.held_out))
    # given groups win over the Demos' ids
    assert cj.fit(AUTO, demos, key=0, groups=np.arange(8)).info.capacity.num_folds == by_sequence.info.capacity.num_folds


def test_the_fit_records_its_key_and_checkpoints_keep_it(demos, model, tmp_path):
    np.testing.assert_array_equal(np.asarray(model.info.key), np.asarray(jax.random.PRNGKey(7)))
    typed = cj.fit(GAUSS, demos, key=jax.random.key(7))
    np.testing.assert_array_equal(np.asarray(typed.info.key), np.asarray(jax.random.PRNGKey(7)))
    assert cj.fit(GAUSS, demos).info.key.tolist() == [0, 0]
    cj.save(model, tmp_path / "m")
    np.testing.assert_array_equal(np.asarray(cj.load(tmp_path / "m").info.key), np.asarray(model.info.key))
    cj.save(model.replace(info=model.info.replace(key=None)), tmp_path / "before_keys")  # as checkpoints saved before
    assert cj.load(tmp_path / "before_keys").info.key is None
    member = cj.sweep(GAUSS, demos, num_states=(3,), seeds=(4,)).model(3, 4)
    np.testing.assert_array_equal(np.asarray(member.info.key), np.asarray(jax.random.PRNGKey(4)))


def test_a_monitor_cross_fits_on_the_demos_ids_and_refits_with_the_models_key(demos, model):
    with pytest.warns(UserWarning, match="knows no failure that runs forwards"):
        mon = cj.fit_monitor(model, demos, "reversed")
    assert mon.info.num_refits == 4 and DEFAULT_CROSS_FIT_SET == "auto" and mon.feature_choice.scores is not None
    explicit = cj.fit_monitor(model, demos.with_ids(None), "reversed", groups=(demos.ids, None), key=7)
    np.testing.assert_array_equal(np.asarray(mon.info.folds), np.asarray(explicit.info.folds))
    np.testing.assert_allclose(np.asarray(mon.info.features), np.asarray(explicit.info.features), rtol=1e-6)
    # fold f is cj.fit without demonstration f's sequences, with the key the model was fitted with
    by_hand = cj.fit(GAUSS, demos[2:], key=7)
    np.testing.assert_allclose(np.asarray(mon.fold_models[0].emission.means), np.asarray(by_hand.emission.means), rtol=1e-6)
    # no ids: in-sample, as before
    assert cj.fit_monitor(model, demos.with_ids(None), "reversed").info.num_refits == 0


def test_negatives_sharing_a_positives_id_are_held_out_with_it(demos, model):
    negatives = demos.reversed()[np.array([0, 3, 5])]  # ids d0, d1, d2
    mon = cj.fit_monitor(model, demos, negatives, features="1d")
    folds = np.asarray(mon.info.folds)
    np.testing.assert_array_equal(folds[8:], folds[[0, 3, 5]])
    # negatives without ids belong to no positive's demonstration: every fold model scores them
    unmatched = cj.fit_monitor(model, demos, [np.asarray(x) for x in negatives.to_sequences()], features="1d")
    assert np.all(np.asarray(unmatched.info.folds)[8:] == -1) and unmatched.info.num_refits == 4


def test_the_k_free_monitor_takes_the_ids_too(demos):
    models = {k: cj.fit(GAUSS.replace(num_states=k), demos, key=0) for k in (2, 3)}
    kfree = cj.fit_kfree_monitor(models, demos, "reversed", features="1d")
    assert all(m.info.num_refits == 4 for m in kfree.members)


def test_more_states_than_the_longest_sequence_warns(demos):
    longest = int(np.max(np.asarray(demos.lengths)))
    with pytest.warns(cj.MoreStatesThanKeyframesWarning, match=f"more than the {longest} keyframes"):
        cj.fit(GAUSS.replace(num_states=longest + 1), demos)
    with pytest.warns(cj.MoreStatesThanKeyframesWarning):
        cj.sweep(GAUSS, demos, num_states=(3, longest + 1), seeds=(0,))
    assert GAUSS.num_states <= longest
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cj.fit(GAUSS, demos)
