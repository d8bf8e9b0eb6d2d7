"""Online alarms: the settled verdict and the progress-aware deviation alarm."""

import jax
import numpy as np
import pytest

import cflow_jax as cj
from cflow_jax.monitor.alarm import ALARM_MARGIN, MIN_ALARM_SPREAD
from test_monitor import CONFIG, skill_sets


@pytest.fixture(scope="module")
def data():
    d = skill_sets(21)
    train, ids, nm, nm_ids, test, test_nm = (d[k] for k in ("train", "ids", "nm", "nm_ids", "test", "test_nm"))
    model = cj.fit(CONFIG, train, jax.random.PRNGKey(0))
    mon = cj.fit_monitor(model, train, nm, groups=(ids, nm_ids), feature_set="predictive")
    return dict(train=train, test=test, test_nm=test_nm, model=model, mon=mon)


def test_settled_alarm_is_where_the_verdict_stops_recovering(data):
    demos = data["test"].concatenate(data["test_nm"])
    res = cj.monitor_online(data["mon"], demos)
    success, lengths = np.asarray(res.success), np.asarray(demos.lengths)
    for r, n in enumerate(lengths):
        settled = int(res.settled_alarm[r])
        if success[r, n - 1]:
            assert settled == -1
        else:
            assert 0 <= settled < n and not np.any(success[r, settled:n])
            assert settled == 0 or success[r, settled - 1]
    assert np.all(np.asarray(res.settled_alarm)[~np.asarray(res.final_success)] >= 0)


def test_deviation_alarm_level_and_firing(data):
    mon, model = data["mon"], data["model"]
    column = cj.monitor.FEATURE_SETS["predictive"].index("progress_deviation")
    n_pos = int(np.sum(np.asarray(mon.info.labels)))
    oof_pos = np.asarray(mon.info.features, np.float64)[:n_pos, column]
    # one alarm column: one spread below the worst out-of-fold success (monitor.alarm)
    level = oof_pos.min() - ALARM_MARGIN * max(oof_pos.std(ddof=1), MIN_ALARM_SPREAD)
    assert mon.alarm_columns == ("progress_deviation",)
    np.testing.assert_allclose(np.asarray(mon.alarm_level), [level], rtol=1e-5)
    # one keyframe of each test success is pushed off the path: the alarm fires there or later
    seqs = data["test"].to_sequences()
    where = [len(s) // 2 for s in seqs]
    detoured = [s + np.where(np.arange(len(s))[:, None] == w, [0.0, 1.5], 0.0) for s, w in zip(seqs, where)]
    bad = cj.monitor_online(mon, detoured)
    ok = cj.monitor_online(mon, data["test"])
    fired, first = np.asarray(bad.deviation_alarm) >= 0, np.asarray(bad.deviation_alarm)
    assert fired.mean() >= 0.9 and np.mean(np.asarray(ok.deviation_alarm) >= 0) <= 0.5
    dev = np.asarray(bad.features)[..., column]
    for r, (a, w) in enumerate(zip(first, where)):
        hits = np.flatnonzero(dev[r, : len(seqs[r])] < level)
        assert a == (hits[0] if hits.size else -1)
    assert np.mean(first[fired] == np.asarray(where)[fired]) >= 0.8  # mostly at the detour itself
    # a thesis monitor has no deviation alarm
    thesis = cj.fit_monitor(model, data["train"], "reversed")
    assert thesis.alarm_level is None
    np.testing.assert_array_equal(np.asarray(cj.monitor_online(thesis, detoured).deviation_alarm), -1)
    with pytest.raises(ValueError, match="alarm_margin"):
        cj.fit_monitor(model, data["train"], "reversed", feature_set="predictive", alarm_margin=-1.0)
