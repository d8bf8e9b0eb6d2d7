"""Cross-fitted monitors that predict with their fold models; monitors bound to their model."""

import warnings

import jax
import numpy as np
import pytest

import cflow_jax as cj
from cflow_jax.monitor import fit_monitor_from_features
from test_monitor import CONFIG, skill_sets


@pytest.fixture(scope="module")
def data():
    d = skill_sets(7)
    train, ids, nm, nm_ids, test, test_nm = (d[k] for k in ("train", "ids", "nm", "nm_ids", "test", "test_nm"))
    model = cj.fit(CONFIG, train, jax.random.PRNGKey(0))
    return dict(train=train, ids=ids, nm=nm, nm_ids=nm_ids, test=test.concatenate(test_nm), model=model)


@pytest.mark.parametrize("kind", ["1d", "2d"])
def test_monitor_holds_its_fold_models_and_decides_on_their_mean_features(data, kind):
    model, train, ids, test = data["model"], data["train"], data["ids"], data["test"]
    mon = cj.fit_monitor(model, train, data["nm"], features=kind, groups=(ids, data["nm_ids"]))
    assert mon.predict_with == "folds" and len(mon.fold_models) == 3 == mon.info.num_refits
    for fold, held_out in enumerate((0, 1, 2)):  # fold f was trained without demo f's positives
        by_hand = cj.fit(CONFIG, train[np.flatnonzero(ids != held_out)], jax.random.PRNGKey(0))
        np.testing.assert_allclose(np.asarray(cj.log_likelihood(mon.fold_models[fold], test)),
                                   np.asarray(cj.log_likelihood(by_hand, test)), rtol=1e-5)
    fs = mon.feature_set  # "thesis" for "1d"; "goal_dims", the default of a cross-fitted "2d" monitor
    features = [np.asarray(cj.monitor_features(m, test, fs, r)) for m, r in zip(mon.fold_models, mon.fold_reference)]
    mean = np.asarray(mon.decide(np.mean(features, axis=0)))
    if kind == "1d":  # the thesis rule does not clip: the mean of the folds' decisions
        np.testing.assert_allclose(mean, np.mean([np.asarray(mon.decide(f)) for f in features], axis=0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(mon.decision_function(test)), mean, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(mon.predict(test)), mean >= 0)
    # ... which is not what the full model would say
    assert not np.allclose(mean, np.asarray(mon.decide(cj.monitor_features(model, test, fs, mon.reference))), atol=1e-2)


def test_calibrated_monitor_shifts_the_full_models_features(data):
    model, train, ids, test = data["model"], data["train"], data["ids"], data["test"]
    mon = cj.fit_monitor(model, train, data["nm"], groups=(ids, data["nm_ids"]), predict_with="calibrated")
    fs = mon.feature_set
    full = np.asarray(cj.monitor_features(model, train, fs, mon.reference))
    diffs = [full[ids != d] - np.asarray(cj.monitor_features(m, train[np.flatnonzero(ids != d)], fs, r))
             for d, m, r in zip((0, 1, 2), mon.fold_models, mon.fold_reference)]
    np.testing.assert_allclose(np.asarray(mon.calibration), np.concatenate(diffs).mean(0), rtol=1e-4, atol=1e-5)
    expected = mon.decide(np.asarray(cj.monitor_features(model, test, fs, mon.reference)) - np.asarray(mon.calibration))
    np.testing.assert_allclose(np.asarray(mon.decision_function(test)), np.asarray(expected), rtol=1e-5, atol=1e-5)


def test_bound_and_two_argument_forms(data):
    model, train, test = data["model"], data["train"], data["test"]
    in_sample = cj.fit_monitor(model, train, data["nm"])
    assert in_sample.model is model and in_sample.fold_models is None
    np.testing.assert_array_equal(np.asarray(in_sample.predict(test)), np.asarray(in_sample.predict(model, test)))
    np.testing.assert_allclose(np.asarray(in_sample.decision_function(test)), np.asarray(in_sample.decision_function(model, test)))
    # a thesis monitor scoring with the full model still takes any model (as before)
    other = cj.fit(CONFIG, train, jax.random.PRNGKey(3))
    np.testing.assert_allclose(np.asarray(in_sample.decision_function(other, test)),
                               np.asarray(in_sample.decide(cj.monitor_features(other, test))), rtol=1e-6)
    folds = cj.fit_monitor(model, train, data["nm"], groups=(data["ids"], data["nm_ids"]))
    np.testing.assert_allclose(np.asarray(folds.decision_function(model, test)), np.asarray(folds.decision_function(test)))
    with pytest.raises(ValueError, match="bound to the model"):
        folds.predict(other, test)
    from_features = fit_monitor_from_features(np.asarray(in_sample.info.features)[: len(train)], np.asarray(in_sample.info.features)[len(train) :])
    with pytest.raises(ValueError, match="holds no model"):
        from_features.predict(test)
    np.testing.assert_array_equal(np.asarray(from_features.predict(model, test)), np.asarray(in_sample.predict(test)))
    with pytest.raises(TypeError, match="pass demos"):
        in_sample.predict(model, test, test)


def test_bad_groups_say_what_to_pass(data):
    model, train, ids, nm = data["model"], data["train"], data["ids"], data["nm"]
    with pytest.raises(ValueError, match=r"one demonstration id per sequence, shape \(12,\)"):
        cj.fit_monitor(model, train, nm, groups=(ids[:-1], data["nm_ids"]), cross_fit=True)
    with pytest.raises(ValueError, match=r"groups\[1\] \(neg_ids\) must give one demonstration id"):
        cj.fit_monitor(model, train, nm, groups=(ids, data["nm_ids"][:3]), cross_fit=True)
    with pytest.raises(ValueError, match="at least 2 distinct demonstration ids"):
        cj.fit_monitor(model, train, nm, groups=(np.zeros(len(train)), np.zeros(len(nm))), cross_fit=True)
    with pytest.raises(ValueError, match="predict_with must be one of"):
        cj.fit_monitor(model, train, nm, groups=(ids, data["nm_ids"]), predict_with="mean")
    with pytest.raises(ValueError, match="groups must be a pair"):
        cj.fit_monitor(model, train, nm, groups=ids)
    # "auto" with one demo falls back to in-sample features, and says so
    with pytest.warns(UserWarning, match="single positive demonstration"):
        mon = cj.fit_monitor(model, train, nm, groups=(np.zeros(len(train)), np.zeros(len(nm))))
    assert mon.fold_models is None and mon.info.num_refits == 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cj.fit_monitor(model, train, nm)  # no groups: in-sample without a word
