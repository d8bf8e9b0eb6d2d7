"""A monitor saves and loads with its models (cj.save / cj.load)."""

import chex
import jax
import numpy as np
import pytest

import cflow_jax as cj
from cflow_jax.monitor import fit_monitor_from_features
from test_monitor import CONFIG, skill


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(5)
    train, ids = skill(rng, [0, 1, 2], per_demo=3)
    nm, nm_ids = skill(rng, [0, 1, 2], per_demo=3, near_miss=True)
    test, _ = skill(rng, [3, 4], per_demo=3)
    model = cj.fit(CONFIG, train, jax.random.PRNGKey(0))
    return dict(train=train, ids=ids, nm=nm, nm_ids=nm_ids, test=test, model=model)


@pytest.mark.parametrize("predict_with, feature_set", [("folds", "all"), ("calibrated", "predictive"), ("full", "goal")])
def test_monitor_round_trip(data, tmp_path, predict_with, feature_set):
    mon = cj.fit_monitor(data["model"], data["train"], data["nm"], groups=(data["ids"], data["nm_ids"]),
                         feature_set=feature_set, predict_with=predict_with)
    cj.save(mon, tmp_path / "mon")
    back = cj.load(tmp_path / "mon")
    assert isinstance(back, cj.Monitor) and back.predict_with == predict_with and back.feature_set == feature_set
    chex.assert_trees_all_equal(back.reference, mon.reference)
    chex.assert_trees_all_equal(back.fold_reference, mon.fold_reference)
    assert len(back.fold_models) == len(mon.fold_models) == 3
    np.testing.assert_array_equal(np.asarray(back.decision_function(data["test"])), np.asarray(mon.decision_function(data["test"])))
    np.testing.assert_array_equal(np.asarray(back.info.features), np.asarray(mon.info.features))
    chex.assert_trees_all_equal((back.feature_low, back.feature_high), (mon.feature_low, mon.feature_high))  # the clip travels
    assert back.info.train_macro_f1 == mon.info.train_macro_f1
    online, online_back = cj.monitor_online(mon, data["test"]), cj.monitor_online(back, data["test"])
    np.testing.assert_array_equal(np.asarray(online_back.deviation_alarm), np.asarray(online.deviation_alarm))
    with pytest.raises(FileExistsError):
        cj.save(mon, tmp_path / "mon")
    in_sample = cj.fit_monitor(data["model"], data["train"], "reversed", features="1d")
    cj.save(in_sample, tmp_path / "mon", overwrite=True)
    again = cj.load(tmp_path / "mon")
    assert again.kind == "1d" and again.fold_models is None and again.threshold == in_sample.threshold
    assert again.feature_low is None and again.feature_high is None  # the thesis rule does not clip


def test_kfree_round_trip_and_errors(data, tmp_path):
    res = cj.sweep(CONFIG, data["train"], num_states=(3, 4), seeds=(0,))
    kf = cj.fit_monitor(res, data["train"], data["nm"], groups=(data["ids"], data["nm_ids"]))
    cj.save(kf, tmp_path / "kf")
    back = cj.load(tmp_path / "kf")
    assert isinstance(back, cj.KFreeMonitor) and back.num_states == (3, 4) and back.chosen == kf.chosen
    np.testing.assert_array_equal(np.asarray(back.decision_function(data["test"])), np.asarray(kf.decision_function(data["test"])))
    f = np.asarray(kf.members[0].info.features)
    with pytest.raises(ValueError, match="holds no model"):
        cj.save(fit_monitor_from_features(f[:9], f[9:], feature_set=kf.members[0].feature_set), tmp_path / "bare")
    (tmp_path / "plain").mkdir()
    (tmp_path / "plain" / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="not a cflow_jax checkpoint"):
        cj.save(kf, tmp_path / "plain", overwrite=True)
    assert (tmp_path / "plain" / "notes.txt").read_text() == "mine"


def _rewrite_rule(path, **changes):
    """Edits a saved monitor's rule.npz: name=array replaces, name=None drops."""
    with np.load(path / "rule.npz") as f:
        arrays = {k: f[k] for k in f.files}
    for name, value in changes.items():
        if value is None:
            arrays.pop(name)
        else:
            arrays[name] = value
    np.savez(path / "rule.npz", **arrays)


def test_monitors_saved_before_the_clip_or_the_goal_by_coordinate(data, tmp_path):
    mon = cj.fit_monitor(data["model"], data["train"], data["nm"], groups=(data["ids"], data["nm_ids"]), feature_set="goal")
    cj.save(mon, tmp_path / "old")
    _rewrite_rule(tmp_path / "old", feature_low=None, feature_high=None)  # as saved before the bounds existed
    back = cj.load(tmp_path / "old")
    assert back.feature_low is None and back.feature_high is None
    f = np.asarray(back.scoring_features(data["test"]))
    unclipped = (f - np.asarray(mon.feature_mean)) / np.asarray(mon.feature_scale) @ np.asarray(mon.weights) + float(mon.bias)
    np.testing.assert_allclose(np.asarray(back.decision_function(data["test"])), unclipped, rtol=1e-5, atol=1e-5)
    every = cj.fit_monitor(data["model"], data["train"], data["nm"], groups=(data["ids"], data["nm_ids"]), feature_set="all")
    cj.save(every, tmp_path / "all")
    old_width = {k: np.asarray(getattr(every, k))[:6] for k in ("weights", "feature_mean", "feature_scale")}
    _rewrite_rule(tmp_path / "all", feature_low=None, feature_high=None, **old_width)  # "all" had 6 columns then
    with pytest.raises(ValueError, match="fit the monitor again"):
        cj.load(tmp_path / "all")

