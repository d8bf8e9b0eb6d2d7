"""cflow_jax.sklearn.SkillMonitor: scikit-learn's conventions around cj.fit + cj.fit_monitor.

Gaussian HMMs with K = 2-3 on one LASA shape, one keyframe sequence per demonstration: 7
successes and 7 truncation near-misses, each near-miss sharing its success's demonstration id.
"""

import jax
import numpy as np
import pytest

from sklearn.base import clone
from sklearn.exceptions import NotFittedError
from sklearn.model_selection import GridSearchCV, GroupKFold, cross_val_score
from sklearn.utils import _safe_indexing

import cflow_jax as cj
from cflow_jax.sklearn import SkillMonitor, as_demos_with_ids


@pytest.fixture(scope="module")
def data():
    """X: 14 (T_i, 4) arrays (successes, then near-misses), y: (14,) 0/1, ids: (14,) demo ids."""
    lasa = cj.datasets.lasa_keyframes("Angle", jax.random.PRNGKey(0), sequences_per_demo=1)
    X = lasa.success.to_sequences() + lasa.near_miss.to_sequences()
    y = np.r_[np.ones(len(lasa.success), int), np.zeros(len(lasa.near_miss), int)]
    ids = np.r_[lasa.success_ids, lasa.near_miss_ids]
    return X, y, ids


def _split(data):
    """Training on demonstrations 0-4, testing on 5-6."""
    X, y, ids = data
    train, test = np.flatnonzero(ids <= 4), np.flatnonzero(ids > 4)
    return [X[i] for i in train], y[train], ids[train], [X[i] for i in test], y[test]


@pytest.fixture(scope="module")
def fitted(data):
    X, y, ids, _, _ = _split(data)
    return SkillMonitor(num_states=3, seed=1).fit(X, y, groups=ids)


def test_it_equals_fit_and_fit_monitor_on_the_same_data_and_key(data, fitted):
    X, y, ids, X_test, _ = _split(data)
    ok = y == 1
    successes = cj.Demos.from_sequences([x for x, s in zip(X, ok) if s], ids=ids[ok])
    failures = cj.Demos.from_sequences([x for x, s in zip(X, ok) if not s], ids=ids[~ok])
    model = cj.fit(cj.GaussianHMMConfig(num_states=3), successes, key=1)
    mon = cj.fit_monitor(model, successes, failures, groups=(ids[ok], ids[~ok]))
    test = cj.Demos.from_sequences(X_test)

    proba = fitted.predict_proba(X_test)
    assert proba.shape == (len(X_test), 2) and proba.dtype == np.float64
    np.testing.assert_allclose(proba.sum(1), 1.0, atol=1e-12)
    np.testing.assert_allclose(proba[:, 1], mon.predict_proba(test), atol=1e-6)
    np.testing.assert_allclose(fitted.decision_function(X_test), mon.decision_function(test), atol=1e-6)
    np.testing.assert_array_equal(fitted.predict(X_test), mon.predict(test).astype(int))
    assert fitted.predict(X_test).dtype.kind == "i"
    np.testing.assert_array_equal(fitted.predict(X_test), (fitted.decision_function(X_test) >= 0).astype(int))
    np.testing.assert_array_equal(fitted.classes_, [0, 1])
    assert fitted.n_features_in_ == 4 and fitted.monitor_.feature_set == mon.feature_set
    np.testing.assert_allclose(np.asarray(fitted.model_.log_transition), np.asarray(model.log_transition), atol=1e-6)
    assert 0.0 <= fitted.score(X_test, _split(data)[4]) <= 1.0

    # the same sequences as a numpy object array, and as a Demos whose ids stand in for groups
    ragged = np.empty(len(X_test), object)
    ragged[:] = X_test
    np.testing.assert_allclose(fitted.predict_proba(ragged), proba, atol=1e-12)
    from_demos = SkillMonitor(num_states=3, seed=1).fit(cj.Demos.from_sequences(X, ids=ids), y)
    np.testing.assert_allclose(from_demos.predict_proba(X_test), proba, atol=1e-6)


def test_cross_val_score_and_grid_search_with_group_k_fold(data):
    X, y, ids = data
    scores = cross_val_score(SkillMonitor(num_states=2), X, y, groups=ids, cv=GroupKFold(2))
    assert scores.shape == (2,) and np.all((scores >= 0) & (scores <= 1))

    search = GridSearchCV(SkillMonitor(), param_grid={"num_states": [2, 3]}, cv=GroupKFold(2), scoring="f1_macro")
    search.fit(X, y, groups=ids)
    assert search.best_params_["num_states"] in (2, 3)
    assert np.all(np.isfinite(search.cv_results_["mean_test_score"]))
    assert search.best_estimator_.model_.num_states == search.best_params_["num_states"]
    assert search.predict_proba(X[:3]).shape == (3, 2)


def test_groups_reach_fit_when_routed(data):
    import sklearn

    X, y, ids = data
    seen = []

    class Recording(SkillMonitor):
        def fit(self, X, y, groups=None):
            seen.append(None if groups is None else np.asarray(groups))
            return super().fit(X, y, groups=groups)

    with sklearn.config_context(enable_metadata_routing=True):
        est = Recording(num_states=2).set_fit_request(groups=True)
        scores = cross_val_score(est, X, y, cv=GroupKFold(2), params={"groups": ids}, error_score="raise")
    assert np.all(np.isfinite(scores)) and len(seen) == 2 and all(g is not None and set(g) < set(ids) for g in seen)


def test_parameters_clone_and_set_params():
    est = SkillMonitor(model="cflow", num_states=4, feature_set="thesis", seed=3, num_folds=2)
    params = est.get_params()
    assert params["model"] == "cflow" and params["num_states"] == 4 and params["feature_set"] == "thesis"
    assert params["seed"] == 3 and params["num_folds"] == 2 and params["features"] == "2d"
    copy = clone(est)
    assert copy is not est and copy.get_params() == params
    assert est.set_params(model="hmm", num_states=2) is est and est.get_params()["num_states"] == 2
    assert est.config() == cj.GaussianHMMConfig(num_states=2)
    assert SkillMonitor(max_iters=7).config().max_iters == 7
    assert SkillMonitor().get_params()["feature_set"] is None  # cj.fit_monitor's own default


def test_clear_errors(data, fitted):
    X, y, ids, X_test, _ = _split(data)
    with pytest.raises(NotFittedError):
        SkillMonitor().predict(X_test)
    with pytest.raises(ValueError, match="one class only"):
        SkillMonitor().fit(X, np.ones(len(X), int))
    with pytest.raises(ValueError, match="labels"):
        SkillMonitor().fit(X, y[:-1])
    with pytest.raises(ValueError, match="0 .failure. and 1"):
        SkillMonitor().fit(X, np.where(y == 1, 2, 0))
    with pytest.raises(ValueError, match="groups must have shape"):
        SkillMonitor().fit(X, y, groups=ids[:-1])
    with pytest.raises(ValueError, match="unknown model kind"):
        SkillMonitor(model="lstm").fit(X, y)
    with pytest.raises(ValueError, match="3 features per keyframe but SkillMonitor was fitted on 4"):
        fitted.predict([x[:, :3] for x in X_test])
    with pytest.raises(ValueError, match="list of .T_i, D. arrays"):
        fitted.predict(X_test[0])


def test_scikit_learn_indexing_of_a_demos_keeps_its_ids(data):
    X, _, ids = data
    demos = cj.Demos.from_sequences(X, ids=ids)
    part = as_demos_with_ids(_safe_indexing(demos, np.array([9, 2, 4])))
    np.testing.assert_array_equal(part.ids, ids[[9, 2, 4]])
    for got, want in zip(part.to_sequences(), demos[np.array([9, 2, 4])].to_sequences()):
        np.testing.assert_array_equal(got, want)
