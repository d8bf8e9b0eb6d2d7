import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cflow_jax as cj
import cflow_jax.fitting.training
from cflow_jax.monitor import fit_monitor_from_features, reversed_negatives

CONFIG = cj.GaussianHMMConfig(num_states=4, max_iters=30)


def skill(rng, demo_ids, per_demo=4, near_miss=False):
    """A half-circle skill, LASA-style: every demo id is one underlying trajectory (own offset
    and radius); each sequence draws 5-8 keyframes of it. Near-misses stop at 50-80 %."""
    seqs, ids = [], []
    for d in demo_ids:
        d_rng = np.random.default_rng(1000 + d)  # the demo's trajectory is fixed by its id
        offset = d_rng.normal(scale=0.15, size=2)
        radius = 1.0 + 0.1 * d_rng.normal()
        for _ in range(per_demo):
            n = int(rng.integers(5, 9))
            end = rng.uniform(0.5, 0.8) if near_miss else 1.0
            s = np.sort(np.concatenate([[0.0], rng.uniform(0, end, n - 2), [end]]))
            x = radius * np.stack([np.cos(np.pi * s), np.sin(np.pi * s)], 1) + offset
            seqs.append(x + 0.02 * rng.normal(size=x.shape))
            ids.append(d)
    return cj.Demos.from_sequences(seqs), np.array(ids)


def skill_sets(seed: int) -> dict:
    """Training successes (demos 0-2) with their near-misses and test successes / near-misses
    (demos 3, 4), drawn in that order from default_rng(seed). Keys: train, ids, nm, nm_ids, test, test_nm."""
    rng = np.random.default_rng(seed)
    train, ids = skill(rng, [0, 1, 2])
    nm, nm_ids = skill(rng, [0, 1, 2], near_miss=True)
    test, _ = skill(rng, [3, 4])
    test_nm, _ = skill(rng, [3, 4], near_miss=True)
    return dict(train=train, ids=ids, nm=nm, nm_ids=nm_ids, test=test, test_nm=test_nm)


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    train, train_ids = skill(rng, [0, 1, 2])
    nm, nm_ids = skill(rng, [0, 1, 2], near_miss=True)
    test, _ = skill(rng, [3, 4, 5])
    test_nm, _ = skill(rng, [3, 4, 5], near_miss=True)
    model = cj.fit(CONFIG, train, jax.random.PRNGKey(0))
    return dict(train=train, ids=train_ids, nm=nm, nm_ids=nm_ids, test=test, test_nm=test_nm, model=model)


# ----------------------------------------------------------------- classifiers on given features


def test_1d_threshold_is_the_midpoint_that_separates():
    pos = np.array([[1.0, 2.0], [2.0, 2.0], [4.0, 1.0]])  # sums 3, 4, 5
    neg = np.array([[0.0, 0.0], [-1.0, 2.0]])  # sums 0, 1
    mon = fit_monitor_from_features(pos, neg, features="1d")
    assert mon.threshold == pytest.approx(2.0)  # the midpoint between 1 and 3
    np.testing.assert_array_equal(np.asarray(mon.decide(np.concatenate([pos, neg])) >= 0), [1, 1, 1, 0, 0])
    assert mon.info.train_macro_f1 == 1.0


def test_1d_threshold_maximises_macro_f1_when_not_separable():
    # sums: pos 1, 3, 5; neg 2, 0  -> the best rule is "sum >= 2.5" (macro-F1 0.8) or ">= 0.5"
    pos = np.array([[1.0, 0.0], [3.0, 0.0], [5.0, 0.0]])
    neg = np.array([[2.0, 0.0], [0.0, 0.0]])
    mon = fit_monitor_from_features(pos, neg, features="1d")
    pred = np.asarray(mon.decide(np.concatenate([pos, neg])) >= 0)
    labels = np.array([1, 1, 1, 0, 0], bool)
    sums = np.array([1, 3, 5, 2, 0])
    best = max(cj.metrics.macro_f1(labels, sums >= c) for c in [-1, 0.5, 1.5, 2.5, 3.5, 4.5, 6])
    assert best == pytest.approx(0.8)  # "sum >= 2.5" (and "sum >= 0.5") get 0.8, by hand
    assert cj.metrics.macro_f1(labels, pred) == pytest.approx(best)
    assert mon.threshold in (0.5, 2.5)


def test_2d_classifier_separates_what_the_sum_cannot(rng):
    t = rng.uniform(-5, 5, size=40)
    pos = np.stack([t[:20] + 0.5, t[:20] - 0.5], 1)  # f1 - f2 = +1
    neg = np.stack([t[20:] - 0.5, t[20:] + 0.5], 1)  # f1 - f2 = -1; the sums overlap
    labels = np.r_[np.ones(20, bool), np.zeros(20, bool)]
    two = fit_monitor_from_features(pos, neg, features="2d")
    one = fit_monitor_from_features(pos, neg, features="1d")
    feats = np.concatenate([pos, neg])
    assert cj.metrics.macro_f1(labels, np.asarray(two.decide(feats) >= 0)) == 1.0
    assert cj.metrics.macro_f1(labels, np.asarray(one.decide(feats) >= 0)) < 0.9
    assert two.kind == "2d" and float(two.weights[0]) > 0 > float(two.weights[1])
    # standardisation is part of the monitor
    np.testing.assert_allclose(np.asarray(two.feature_mean), feats.mean(0), rtol=1e-5, atol=1e-5)


def test_2d_classifier_is_class_balanced(rng):
    pos = rng.normal(loc=(1.0, 1.0), size=(50, 2))
    neg = rng.normal(loc=(-1.0, -1.0), size=(5, 2))
    mon = fit_monitor_from_features(pos, neg, features="2d")
    # unweighted logistic regression would push the boundary toward the rare class; balanced
    # weights keep it near the middle: the midpoint of the two centres is close to 0.
    assert abs(float(mon.decide(np.array([0.0, 0.0])))) < 1.0
    assert float(mon.decide(np.array([-1.0, -1.0]))) < 0 < float(mon.decide(np.array([1.0, 1.0])))


def test_2d_scale_floor_keeps_a_nearly_constant_column_from_deciding(monkeypatch):
    """A column that barely varies in training (here by 1e-3 nat) gets scale MIN_FEATURE_SCALE,
    so values inside its training range cannot outvote a column that separates by 4 std."""
    import cflow_jax.monitor.classifier as classifier

    rng = np.random.default_rng(0)
    pos = np.c_[rng.normal(2.0, 1.0, 40), 1e-3 * rng.normal(size=40)]
    neg = np.c_[rng.normal(-2.0, 1.0, 40), 1e-3 * rng.normal(size=40) - 2e-3]
    train = np.r_[pos, neg]
    inside = np.array([[1.0, train[:, 1].min()], [-1.0, train[:, 1].max()]])  # the quiet column against the class, within range
    mon = fit_monitor_from_features(pos, neg, features="2d")
    np.testing.assert_allclose(np.asarray(mon.feature_scale)[1], classifier.MIN_FEATURE_SCALE)
    assert float(np.asarray(mon.feature_scale)[0]) > 1.0  # a column that varies keeps its own spread
    assert list(np.asarray(mon.decide(inside)) >= 0) == [True, False]
    monkeypatch.setattr(classifier, "MIN_FEATURE_SCALE", 1e-12)  # without the floor the quiet column decides
    assert list(np.asarray(fit_monitor_from_features(pos, neg, features="2d").decide(inside)) >= 0) == [False, True]


def test_2d_rule_does_not_extrapolate_beyond_its_training_range(rng):
    pos = np.c_[rng.normal(2.0, 1.0, 30), rng.normal(0.0, 0.3, 30)]
    neg = np.c_[rng.normal(-2.0, 1.0, 30), rng.normal(0.0, 0.3, 30)]
    mon = fit_monitor_from_features(pos, neg, features="2d")
    train = np.r_[pos, neg]
    np.testing.assert_allclose(np.asarray(mon.feature_low), train.min(0), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(mon.feature_high), train.max(0), rtol=1e-6)
    far = np.array([[1.0, -40.0], [1.0, 40.0]])  # the second column far outside anything seen in training
    at_edge = np.array([[1.0, train[:, 1].min()], [1.0, train[:, 1].max()]])
    np.testing.assert_allclose(np.asarray(mon.decide(far)), np.asarray(mon.decide(at_edge)), rtol=1e-6)
    assert np.all(np.asarray(mon.decide(far)) > 0)  # the separating column still decides


def test_fit_monitor_from_features_needs_the_name_of_a_set_by_dimension(rng):
    pos, neg = rng.normal(1.0, size=(10, 6)), rng.normal(-1.0, size=(10, 6))
    with pytest.raises(ValueError, match="name the set, feature_set='goal_dims'"):
        fit_monitor_from_features(pos, neg)
    assert fit_monitor_from_features(pos, neg, feature_set="goal_dims").feature_set == "goal_dims"  # D = 4
    assert fit_monitor_from_features(pos[:, :3], neg[:, :3]).feature_set == "goal"
    with pytest.raises(ValueError, match="has 6 \\+ D features"):
        fit_monitor_from_features(pos, neg, feature_set="all")


# ----------------------------------------------------------------- on a fitted model


def test_features_are_per_keyframe_log_likelihood_and_log_terminal(data):
    model, test = data["model"], data["test"]
    f = np.asarray(cj.monitor_features(model, test))
    assert f.shape == (len(test), 2)
    ll = np.asarray(cj.log_likelihood(model, test)) / np.asarray(test.lengths)
    np.testing.assert_allclose(f[:, 0], ll, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(f[:, 1], np.log(np.asarray(cj.terminal_probability(model, test))), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("kind", ["1d", "2d"])
def test_reversed_negatives_give_high_f1_on_test_data(data, kind):
    model = data["model"]
    mon = cj.fit_monitor(model, data["train"], "reversed", features=kind)
    assert mon.kind == kind
    test = data["test"]
    y = np.r_[np.ones(len(test), bool), np.zeros(len(test), bool)]
    pred = np.r_[np.asarray(mon.predict(model, test)), np.asarray(mon.predict(model, test.reversed()))]
    assert cj.metrics.macro_f1(y, pred) >= 0.9
    # "reversed" is exactly positives.reversed()
    explicit = cj.fit_monitor(model, data["train"], reversed_negatives(data["train"]), features=kind)
    np.testing.assert_allclose(np.asarray(explicit.info.features), np.asarray(mon.info.features))


@pytest.mark.parametrize("kind", ["1d", "2d"])
def test_near_miss_negatives(data, kind):
    model = data["model"]
    mon = cj.fit_monitor(model, data["train"], data["nm"], features=kind)
    test, test_nm = data["test"], data["test_nm"]
    y = np.r_[np.ones(len(test), bool), np.zeros(len(test_nm), bool)]
    pred = np.r_[np.asarray(mon.predict(model, test)), np.asarray(mon.predict(model, test_nm))]
    assert cj.metrics.macro_f1(y, pred) >= 0.9
    d = np.asarray(mon.decision_function(model, test))
    np.testing.assert_array_equal(d >= 0, np.asarray(mon.predict(model, test)))
    np.testing.assert_allclose(d, np.asarray(mon.decide(mon.features(model, test))), rtol=1e-6)


# ----------------------------------------------------------------- cross-fitting


def test_cross_fit_uses_out_of_fold_models(data, monkeypatch):
    model, train, ids, nm, nm_ids = data["model"], data["train"], data["ids"], data["nm"], data["nm_ids"]
    calls = []
    real_fit = cflow_jax.fitting.training.fit

    def counting_fit(config, demos, key=None, **kw):
        calls.append(len(demos))
        return real_fit(config, demos, key, **kw)

    monkeypatch.setattr(cflow_jax.fitting.training, "fit", counting_fit)
    mon = cj.fit_monitor(model, train, nm, features="2d", feature_set="thesis", cross_fit=True, groups=(ids, nm_ids), key=jax.random.PRNGKey(0))
    assert len(calls) == 3 == mon.info.num_refits  # leave-one-demo-out over 3 demo ids
    assert calls == [int(np.sum(ids != d)) for d in (0, 1, 2)]  # each refit sees the other demos only

    folds = np.asarray(mon.info.folds)
    pos_folds, neg_folds = folds[: len(train)], folds[len(train) :]
    for d in np.unique(ids):  # a fold never splits a demonstration, positives and negatives alike
        assert np.unique(np.r_[pos_folds[ids == d], neg_folds[nm_ids == d]]).size == 1

    # out-of-fold features are those of a model refitted without the held-out demo
    oof = np.asarray(mon.info.features)
    refit = real_fit(model.config, train[np.flatnonzero(ids != 1)], jax.random.PRNGKey(0))
    np.testing.assert_allclose(oof[: len(train)][ids == 1], np.asarray(cj.monitor_features(refit, train[np.flatnonzero(ids == 1)])), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(oof[len(train) :][nm_ids == 1], np.asarray(cj.monitor_features(refit, nm[np.flatnonzero(nm_ids == 1)])), rtol=1e-4, atol=1e-4)

    # ... differ from the in-sample ones, which are over-confident
    in_sample = np.asarray(cj.monitor_features(model, train))
    assert not np.allclose(oof[: len(train)], in_sample, atol=1e-3)
    assert oof[: len(train), 0].mean() < in_sample[:, 0].mean()

    # by default the monitor predicts with its fold models: the decision on their mean features,
    # each clipped to its training range
    test = data["test"]
    assert mon.predict_with == "folds" and len(mon.fold_models) == 3
    mean_features = np.mean([np.asarray(cj.monitor_features(m, test)) for m in mon.fold_models], axis=0)
    clipped = np.clip(mean_features, oof.min(0), oof.max(0))
    by_hand = (clipped - np.asarray(mon.feature_mean)) / np.asarray(mon.feature_scale) @ np.asarray(mon.weights) + float(mon.bias)
    np.testing.assert_allclose(np.asarray(mon.decision_function(test)), by_hand, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(mon.feature_low), oof.min(0), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(mon.feature_high), oof.max(0), rtol=1e-6)
    # predict_with="full" predicts with the original model
    full = cj.fit_monitor(model, train, nm, cross_fit=True, groups=(ids, nm_ids), predict_with="full", feature_set="thesis")
    np.testing.assert_allclose(np.asarray(full.decision_function(model, test)), np.asarray(full.decide(cj.monitor_features(model, test))), rtol=1e-6)


def test_cross_fit_num_folds_and_reversed(data, monkeypatch):
    model, train, ids = data["model"], data["train"], data["ids"]
    calls = []
    real_fit = cflow_jax.fitting.training.fit
    monkeypatch.setattr(cflow_jax.fitting.training, "fit", lambda *a, **k: calls.append(1) or real_fit(*a, **k))
    mon = cj.fit_monitor(model, train, "reversed", features="1d", cross_fit=True, groups=(ids, None), num_folds=2)
    assert len(calls) == 2 == mon.info.num_refits
    folds = np.asarray(mon.info.folds)
    assert set(folds.tolist()) == {0, 1}
    # reversed negatives share their positive's fold
    np.testing.assert_array_equal(folds[: len(train)], folds[len(train) :])
    for d in np.unique(ids):
        assert np.unique(folds[: len(train)][ids == d]).size == 1


def test_cross_fit_negatives_of_unseen_demos(data):
    model, train, ids = data["model"], data["train"], data["ids"]
    extra_nm, extra_ids = skill(np.random.default_rng(5), [7], per_demo=2, near_miss=True)
    mon = cj.fit_monitor(model, train, extra_nm, cross_fit=True, groups=(ids, extra_ids), num_folds=2, predict_with="full",
                         feature_set="goal_dims")
    # no fold holds a negative: a fixed set needs no choice ...
    assert mon.feature_set == "goal_dims" and mon.info.feature_scores is None and mon.reference is not None
    # ... "auto" (the default) fits models of the failures: with the failures of one demonstration no fold
    # keeps any to fit them on, and it says so
    with pytest.raises(ValueError, match="every negative is held out by this fold \\(give negatives from two or more demonstrations\\)"):
        cj.fit_monitor(model, train, extra_nm, groups=(ids, extra_ids), num_folds=2)
    np.testing.assert_array_equal(np.asarray(mon.info.folds)[len(train) :], -1)
    by_full_model = cj.monitor_features(model, extra_nm, "goal_dims", mon.reference)
    np.testing.assert_allclose(np.asarray(mon.info.features)[len(train) :], np.asarray(by_full_model), rtol=1e-5)
    # a monitor that predicts with its fold models scores them as it will score a new execution
    folds = cj.fit_monitor(model, train, extra_nm, cross_fit=True, groups=(ids, extra_ids), num_folds=2, feature_set="goal_dims")
    mean_of_folds = np.mean([np.asarray(cj.monitor_features(m, extra_nm, "goal_dims", r))
                             for m, r in zip(folds.fold_models, folds.fold_reference)], axis=0)
    np.testing.assert_allclose(np.asarray(folds.info.features)[len(train) :], mean_of_folds, rtol=1e-5, atol=1e-6)


def test_cross_fit_errors(data):
    model, train, ids = data["model"], data["train"], data["ids"]
    with pytest.raises(ValueError, match="groups"):
        cj.fit_monitor(model, train, "reversed", cross_fit=True)
    with pytest.raises(ValueError, match="at least 2 distinct"):
        cj.fit_monitor(model, train, "reversed", cross_fit=True, groups=(np.zeros(len(train)), None))
    with pytest.raises(ValueError, match="one demonstration id per sequence"):
        cj.fit_monitor(model, train, "reversed", cross_fit=True, groups=(ids[:-1], None))
    with pytest.raises(ValueError, match="num_folds"):
        cj.fit_monitor(model, train, "reversed", cross_fit=True, groups=(ids, None), num_folds=4)
    with pytest.raises(ValueError, match="neg_ids"):
        cj.fit_monitor(model, train, data["nm"], cross_fit=True, groups=(ids, None))


def test_fit_monitor_errors(data):
    model, train = data["model"], data["train"]
    with pytest.raises(ValueError, match="'1d' or '2d'"):
        cj.fit_monitor(model, train, "reversed", features="3d")
    with pytest.raises(ValueError, match="'reversed'"):
        cj.fit_monitor(model, train, "backwards")
    with pytest.raises(ValueError, match="^positives: the demos have 3 features but the model"):
        cj.fit_monitor(model, [np.zeros((4, 3))], "reversed")
    with pytest.raises(ValueError, match="^negatives: no sequences given"):  # the error names the argument
        cj.fit_monitor(model, train, [])
    with pytest.raises(ValueError, match="^negatives: the demos have 3 features"):
        cj.fit_monitor(model, train, [np.zeros((4, 3))])
    with pytest.raises(ValueError, match="threshold is defined"):
        _ = cj.fit_monitor(model, train, "reversed", features="2d").threshold
    with pytest.raises(ValueError, match="non-finite"):
        fit_monitor_from_features(np.array([[np.nan, 0.0]]), np.array([[0.0, 0.0]]))


# ----------------------------------------------------------------- online monitoring


@pytest.mark.parametrize("kind", ["1d", "2d"])
def test_online_matches_offline_at_every_prefix(data, kind):
    model = data["model"]
    mon = cj.fit_monitor(model, data["train"], data["nm"], features=kind)
    demos = data["test"].concatenate(data["test_nm"])
    res = cj.monitor_online(model, mon, demos)
    lengths = np.asarray(demos.lengths)
    r_idx = np.arange(len(demos))
    feats = np.asarray(res.features)
    # last keyframe = offline features and verdict
    np.testing.assert_allclose(feats[r_idx, lengths - 1], np.asarray(cj.monitor_features(model, demos)), rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(res.final_success), np.asarray(mon.predict(model, demos)))
    # every prefix = offline features of the truncated demo
    seqs = demos.to_sequences()
    for t in range(1, demos.max_length + 1):
        rows = np.flatnonzero(lengths >= t)
        prefix = cj.Demos.from_sequences([seqs[r][:t] for r in rows])
        np.testing.assert_allclose(feats[rows, t - 1], np.asarray(cj.monitor_features(model, prefix)), rtol=1e-5, atol=1e-5)
    # padding and the first alarm
    mask = np.asarray(res.mask)
    assert np.all(np.isnan(feats[~mask])) and not np.any(np.asarray(res.success)[~mask])
    dec = np.asarray(res.decision)
    for r in range(len(demos)):
        alarms = np.flatnonzero(dec[r, : lengths[r]] < 0)
        assert res.first_alarm[r] == (alarms[0] if alarms.size else -1)
    # near-misses raise alarms
    assert np.all(np.asarray(res.first_alarm)[len(data["test"]) :] >= 0)


def test_online_single_demo(data):
    model = data["model"]
    mon = cj.fit_monitor(model, data["train"], "reversed")
    seq = data["test"].to_sequences()[0]
    res = cj.monitor_online(model, mon, seq)
    assert res.features.shape == (len(seq), 2) and res.first_alarm.shape == ()
    batch = cj.monitor_online(model, mon, [seq])
    np.testing.assert_allclose(np.asarray(res.decision), np.asarray(batch.decision[0]), rtol=1e-6)
    with pytest.raises(ValueError, match="Monitor"):
        cj.monitor_online(model, "not a monitor", seq)
