"""Path-aware features, the calibrated probability, alarms and streaming (one monitor shared)."""

import io
import json

import chex
import jax
import numpy as np
import pytest

import cflow_jax as cj
from cflow_jax.cli.stream import run_stream
from cflow_jax.monitor import features as mf
from cflow_jax.monitor.alarm import MIN_ALARM_SPREAD, alarm_columns, fit_alarm_levels
from cflow_jax.monitor.classifier import MIN_SLOPE, fit_platt, platt_targets
from test_monitor import CONFIG, skill_sets


def detoured(demos, lift=0.6):
    """Each sequence with its middle keyframe pushed off the half circle (reaches the goal)."""
    out = []
    for s in demos.to_sequences():
        s = s.copy()
        s[len(s) // 2] += [0.0, lift]
        out.append(s)
    return cj.Demos.from_sequences(out)


@pytest.fixture(scope="module")
def data():
    d = skill_sets(5)
    model = cj.fit(CONFIG, d["train"], jax.random.PRNGKey(0))
    nm = detoured(d["train"])
    mon = cj.fit_monitor(model, d["train"], nm, groups=(d["ids"], d["ids"]), feature_set="contrast")
    return dict(d, model=model, nm=nm, mon=mon, test_detour=detoured(d["test"]))


def _stream_all(mon, demos):
    """Every execution streamed: lists of (T_r, F) features, (T_r,) p_success, (T_r,) alarm, (T_r, K) belief."""
    stream = mon.stream()
    feats, probs, alarms, beliefs = [], [], [], []
    for seq in demos.to_sequences():
        stream.reset()
        outs = [stream.step(x) for x in seq]
        feats.append(np.stack([o.features for o in outs]))
        probs.append(np.array([o.p_success for o in outs]))
        alarms.append(np.array([o.alarm for o in outs]))
        beliefs.append(np.stack([o.belief for o in outs]))
    return feats, probs, alarms, beliefs


def test_streamed_features_equal_online_and_offline_for_every_prefix(data):
    mon = data["mon"]
    demos = data["test"].concatenate(data["test_detour"])
    feats, probs, alarms, beliefs = _stream_all(mon, demos)
    online = cj.monitor_online(mon, demos)
    seqs = demos.to_sequences()
    for r, seq in enumerate(seqs):
        n = len(seq)
        np.testing.assert_allclose(feats[r], np.asarray(online.features)[r, :n], rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(probs[r], np.asarray(online.probability)[r, :n], rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(alarms[r], np.asarray(online.alarm)[r, :n])
        np.testing.assert_allclose(beliefs[r].sum(axis=1), 1.0, atol=1e-5)
        np.testing.assert_allclose(beliefs[r][-1], np.asarray(cj.filtered_posteriors(mon.model, [seq]))[0, n - 1], atol=1e-5)
    for t in range(1, demos.max_length + 1):  # offline: the monitor on the truncated executions
        rows = [r for r in range(len(seqs)) if len(seqs[r]) >= t]
        prefix = cj.Demos.from_sequences([seqs[r][:t] for r in rows])
        np.testing.assert_allclose([feats[r][t - 1] for r in rows], np.asarray(mon.scoring_features(prefix)), rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose([probs[r][t - 1] for r in rows], np.asarray(mon.predict_proba(prefix)), atol=1e-5)
    whole = np.asarray(mon.predict_proba(demos))
    np.testing.assert_allclose([p[-1] for p in probs], whole, atol=1e-5)
    # alarms latch: once raised, raised for the rest of the execution
    assert all(np.all(np.diff(a.astype(int)) >= 0) for a in alarms)


def test_predict_is_the_probability_at_one_half(data):
    mon = data["mon"]
    for demos in (data["test"], data["test_detour"], data["train"]):
        p = np.asarray(mon.predict_proba(demos))
        chex.assert_shape(p, (len(demos),))
        assert np.all((p >= 0) & (p <= 1))
        np.testing.assert_array_equal(np.asarray(mon.predict(demos)), p >= 0.5)
        np.testing.assert_array_equal(p >= 0.5, np.asarray(mon.decision_function(demos)) >= 0)  # no intercept: the verdict's sign


def test_the_ratio_is_the_difference_of_the_two_models_log_likelihoods(data):
    mon, demos = data["mon"], data["test"].concatenate(data["test_detour"])
    names = mf.feature_names("contrast", mon.model.num_features)
    f = np.asarray(cj.monitor_features(mon.model, demos, "contrast", mon.reference), np.float64)
    negative = mon.reference.negative
    expected = np.asarray(cj.log_likelihood(mon.model, demos), np.float64) - np.asarray(cj.log_likelihood(negative, demos), np.float64)
    lengths = np.asarray(demos.lengths)
    np.testing.assert_allclose(f[:, names.index("log_likelihood_ratio_per_keyframe")] * lengths, expected, rtol=1e-5, atol=1e-4)
    assert np.all(f[:, names.index("log_likelihood_ratio_cusum")] <= 0)


def test_contrast_monitor_separates_detours_and_alarms_on_them(data):
    mon = data["mon"]
    assert mon.alarm_columns == ("log_likelihood_ratio_cusum",)
    assert len(mon.fold_models) == 3 and all(ref.negative is not None for ref in mon.fold_reference)
    ok, bad = np.asarray(mon.predict_proba(data["test"])), np.asarray(mon.predict_proba(data["test_detour"]))
    y = np.r_[np.ones(len(ok), bool), np.zeros(len(bad), bool)]
    assert cj.metrics.roc_auc(y, np.r_[ok, bad]) >= 0.8 and ok.mean() > bad.mean() + 0.15
    online_ok, online_bad = cj.monitor_online(mon, data["test"]), cj.monitor_online(mon, data["test_detour"])
    fired_bad, fired_ok = np.asarray(online_bad.deviation_alarm), np.asarray(online_ok.deviation_alarm)
    assert np.mean(fired_bad >= 0) > np.mean(fired_ok >= 0) and np.mean(fired_ok >= 0) <= 0.25
    detour_at = np.asarray(data["test_detour"].lengths) // 2
    assert np.all(fired_bad[fired_bad >= 0] >= detour_at[fired_bad >= 0])  # never before the execution leaves the path


def test_alarm_levels_by_hand():
    rng = np.random.default_rng(0)
    names = ("log_likelihood_per_keyframe", "progress_deviation", "log_likelihood_ratio_cusum")
    f = rng.normal(size=(12, 3)) * [1.0, 2.0, 0.1]
    columns, levels = fit_alarm_levels(f, names, 1.5)
    assert columns == ("progress_deviation", "log_likelihood_ratio_cusum") == alarm_columns(names)
    expected = f[:, 1:].min(0) - 1.5 * np.maximum(f[:, 1:].std(0, ddof=1), MIN_ALARM_SPREAD)
    np.testing.assert_allclose(levels, expected, rtol=1e-12)
    assert np.all(levels < f[:, 1:].min(0))  # no training success raises the alarm
    assert fit_alarm_levels(f, ("log_likelihood_per_keyframe",))[0] == ()
    with pytest.raises(ValueError, match="alarm_margin"):
        fit_alarm_levels(f, names, -0.5)


def test_platt_scaling():
    rng = np.random.default_rng(1)
    d = rng.normal(scale=3.0, size=4000)
    y = rng.uniform(size=d.size) < 1 / (1 + np.exp(-0.5 * d))  # true slope 0.5
    a, b = fit_platt(d, y)
    assert b == 0.0 and a == pytest.approx(0.5, rel=0.1)
    a2, b2 = fit_platt(d + 1.0, y, intercept=True)
    assert a2 == pytest.approx(0.5, rel=0.1) and b2 == pytest.approx(-0.5, abs=0.15)
    # Decisions ranking the wrong way: no confidence, but the rule's verdict (a slope of 0 would
    # call every execution a success).
    a_wrong, _ = fit_platt(-d, y)
    assert a_wrong == MIN_SLOPE
    p_wrong = 1 / (1 + np.exp(-a_wrong * -d))
    np.testing.assert_allclose(p_wrong, 0.5, atol=0.01)
    np.testing.assert_array_equal(p_wrong >= 0.5, -d >= 0)
    sep = np.array([-2.0, -1.0, 1.0, 2.0])
    a3, _ = fit_platt(sep, sep > 0)  # separable: Platt's targets keep the slope finite
    assert 0 < a3 < 10
    np.testing.assert_allclose(platt_targets(np.array([True, True, False])), [0.75, 0.75, 1 / 3])
    with pytest.raises(ValueError, match="both classes"):
        fit_platt(d, np.ones(d.size, bool))


def test_stream_rejects_bad_keyframes_and_keeps_its_state(data):
    mon, seq = data["mon"], data["test_detour"].to_sequences()[0]
    stream = mon.stream()
    clean = [stream.step(x).p_success for x in seq]
    stream.reset()
    got = []
    for t, x in enumerate(seq):
        if t == 2:
            with pytest.raises(ValueError, match=r"shape \(2,\)"):
                stream.step(np.r_[x, 0.0])
            with pytest.raises(ValueError, match="NaN or infinite"):
                stream.step([np.nan, 0.0])
        got.append(stream.step(x).p_success)
    np.testing.assert_allclose(got, clean, rtol=1e-6)
    assert stream.keyframe == len(seq)


def test_stream_state_survives_a_reload_and_refuses_another_monitor(data, tmp_path):
    mon, seq = data["mon"], data["test"].to_sequences()[1]
    stream = mon.stream()
    for x in seq[:3]:
        stream.step(x)
    snapshot = stream.state()
    rest = [stream.step(x).p_success for x in seq[3:]]
    cj.save(mon, tmp_path / "mon")
    loaded = cj.load(tmp_path / "mon")
    np.testing.assert_allclose(np.asarray(loaded.predict_proba(data["test"])), np.asarray(mon.predict_proba(data["test"])), rtol=1e-6)
    assert loaded.alarm_columns == mon.alarm_columns and loaded.reference.negative is not None
    resumed = loaded.stream(state=snapshot)
    assert resumed.keyframe == 3
    np.testing.assert_allclose([resumed.step(x).p_success for x in seq[3:]], rest, rtol=1e-6)
    other = cj.fit_monitor(data["model"], data["train"], data["nm"], groups=(data["ids"], data["ids"]), feature_set="path")
    with pytest.raises(ValueError, match="another monitor"):
        other.stream(state=snapshot)


def test_cli_stream_lines(data):
    mon = data["mon"]
    seqs = data["test"].to_sequences()[:2]
    lines = [",".join(f"{v:.6f}" for v in x) + "\n" for x in seqs[0]]
    lines.insert(1, "1.0,2.0,3.0\n")  # a wrong line: an error record, the execution goes on
    lines += ["\n"] + [" ".join(f"{v:.6f}" for v in x) + "\n" for x in seqs[1]]
    out = io.StringIO()
    assert run_stream(mon, lines, out) == 0
    records = [json.loads(line) for line in out.getvalue().splitlines()]
    errors = [r for r in records if "error" in r]
    assert len(errors) == 1 and "2 numbers" in errors[0]["error"] and errors[0]["keyframe"] == 1
    good = [r for r in records if "error" not in r]
    assert [r["execution"] for r in good] == [0] * len(seqs[0]) + [1] * len(seqs[1])
    assert [r["keyframe"] for r in good] == list(range(len(seqs[0]))) + list(range(len(seqs[1])))
    ends = [good[len(seqs[0]) - 1]["p_success"], good[-1]["p_success"]]
    np.testing.assert_allclose(ends, np.asarray(mon.predict_proba(cj.Demos.from_sequences(seqs))), atol=1e-5)
    assert all(len(r["belief"]) == mon.model.num_states for r in good)


@pytest.mark.parametrize("kwargs", [dict(cross_fit=False), dict(predict_with="full"), dict(predict_with="calibrated", feature_set="path")])
def test_every_kind_of_monitor_streams_to_its_offline_probability(data, kwargs):
    groups = None if kwargs.get("cross_fit") is False else (data["ids"], data["ids"])
    mon = cj.fit_monitor(data["model"], data["train"], data["nm"], groups=groups, **kwargs)
    demos = data["test"].concatenate(data["test_detour"])
    _, probs, _, beliefs = _stream_all(mon, demos)
    np.testing.assert_allclose([p[-1] for p in probs], np.asarray(mon.predict_proba(demos)), atol=1e-5)
    assert all(b.shape[1] == mon.model.num_states for b in beliefs)
