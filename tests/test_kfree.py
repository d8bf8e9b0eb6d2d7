"""The K-free monitor over a sweep's K."""

import jax
import numpy as np
import pytest

import cflow_jax as cj
from test_monitor import CONFIG, skill_sets


@pytest.fixture(scope="module")
def data():
    d = skill_sets(11)
    train, ids, nm, nm_ids, test, test_nm = (d[k] for k in ("train", "ids", "nm", "nm_ids", "test", "test_nm"))
    res = cj.sweep(CONFIG, train, num_states=(3, 4), seeds=(0, 1))
    return dict(train=train, ids=ids, nm=nm, nm_ids=nm_ids, test=test.concatenate(test_nm), res=res)


def test_ensemble_and_select_over_a_sweep(data):
    res, train, test = data["res"], data["train"], data["test"]
    groups = (data["ids"], data["nm_ids"])
    kf = cj.fit_monitor(res, train, data["nm"], groups=groups)
    assert isinstance(kf, cj.KFreeMonitor) and kf.num_states == (3, 4) and kf.combine == "ensemble"
    pred = np.asarray(kf.predict(test))
    assert pred.shape == (len(test),) and pred.dtype == bool
    members = np.asarray(kf.member_decisions(test))
    assert members.shape == (2, len(test))
    np.testing.assert_allclose(np.asarray(kf.decision_function(test)), members.mean(0), rtol=1e-6)
    for k, m in zip(kf.num_states, kf.members):  # every member is cross-fitted on models with its own K
        assert m.model.num_states == k and all(f.num_states == k for f in m.fold_models)
        seed = res.seeds[int(np.argmax(np.asarray(res.train_log_likelihood)[res.num_states.index(k)]))]
        np.testing.assert_allclose(np.asarray(cj.log_likelihood(m.model, test)), np.asarray(cj.log_likelihood(res.model(k, seed), test)), rtol=1e-6)
    sel = cj.fit_kfree_monitor(res, train, data["nm"], groups=groups, combine="select")
    assert sel.chosen in (3, 4) and sel.train_macro_f1[sel.num_states.index(sel.chosen)] == max(sel.train_macro_f1)
    np.testing.assert_allclose(np.asarray(sel.decision_function(test)), np.asarray(sel.member(sel.chosen).decision_function(test)), rtol=1e-6)


def test_a_single_k_equals_the_ordinary_monitor(data):
    train, test, groups = data["train"], data["test"], (data["ids"], data["nm_ids"])
    res = cj.sweep(CONFIG, train, num_states=(4,), seeds=(0,))
    kf = cj.fit_kfree_monitor(res, train, data["nm"], groups=groups, feature_set="predictive")
    model = cj.fit(CONFIG, train, jax.random.PRNGKey(0))
    ordinary = cj.fit_monitor(model, train, data["nm"], groups=groups, feature_set="predictive")
    # one member: the ensemble's log-odds are the monitor's own, its probability and verdict the monitor's
    logits = float(ordinary.proba_slope) * np.asarray(ordinary.decision_function(test))
    np.testing.assert_allclose(np.asarray(kf.decision_function(test)), logits, rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(np.asarray(kf.predict_proba(test)), np.asarray(ordinary.predict_proba(test)), rtol=1e-3, atol=1e-3)
    np.testing.assert_array_equal(np.asarray(kf.predict(test)), np.asarray(ordinary.predict(test)))
    # a {K: model} dict, in-sample
    in_sample = cj.fit_kfree_monitor({4: model}, train, data["nm"])
    plain = cj.fit_monitor(model, train, data["nm"])
    np.testing.assert_allclose(np.asarray(in_sample.decision_function(test)),
                               float(plain.proba_slope) * np.asarray(plain.decision_function(test)), rtol=1e-6)


def test_bad_input(data):
    res, train, nm = data["res"], data["train"], data["nm"]
    model = res.model(3, 0)
    with pytest.raises(ValueError, match="combine must be one of"):
        cj.fit_kfree_monitor(res, train, nm, combine="vote")
    with pytest.raises(ValueError, match="non-empty"):
        cj.fit_kfree_monitor({}, train, nm)
    with pytest.raises(ValueError, match="fitted HMM"):
        cj.fit_kfree_monitor({3: "model"}, train, nm)
    with pytest.raises(ValueError, match="two models with K=3"):
        cj.fit_kfree_monitor([model, res.model(3, 1)], train, nm)
    with pytest.raises(ValueError, match="seeds is only used"):
        cj.fit_kfree_monitor({3: model}, train, nm, seeds=0)
    with pytest.raises(ValueError, match="one demonstration id per sequence"):
        cj.fit_monitor(res, train, nm, groups=(data["ids"][:5], data["nm_ids"]))
    with pytest.raises(ValueError, match="at least 2 distinct"):
        cj.fit_monitor(res, train, nm, groups=(np.zeros(len(train)), np.zeros(len(nm))), cross_fit=True)
    with pytest.raises(ValueError, match="not a member"):
        cj.fit_kfree_monitor({3: model}, train, nm).member(5)
    with pytest.raises(ValueError, match="cj.sweep result"):
        cj.fit_monitor("model", train, nm)


def test_auto_combine_is_select_for_fixed_capacity_flows_and_the_ensemble_otherwise(data):
    from conftest import SMALL_FLOW

    from cflow_jax.monitor.kfree import default_combine

    train, nm = data["train"], data["nm"]
    assert cj.fit_kfree_monitor(data["res"], train, nm).combine == "ensemble"
    flows = {k: cj.fit(cj.CFlowHMMConfig(num_states=k, **{**SMALL_FLOW, "max_iters": 3}), train, key=0) for k in (2, 3)}
    chose = cj.fit(cj.CFlowHMMConfig(num_states=2, **{**SMALL_FLOW, "max_iters": 3, "capacity": "auto"}), train, key=0)
    assert chose.info.capacity is not None and default_combine(chose) == "ensemble"
    kf = cj.fit_kfree_monitor(flows, train, nm)
    assert kf.combine == "select" and kf.chosen in (2, 3)
    np.testing.assert_allclose(np.asarray(kf.decision_function(data["test"])), np.asarray(kf.member(kf.chosen).decision_function(data["test"])), rtol=1e-6)
