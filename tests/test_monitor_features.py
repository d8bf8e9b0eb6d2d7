"""Monitoring feature sets: thesis and predictive columns by hand, prefixes, jit, fitting."""

import chex
import jax
import numpy as np
import pytest

import cflow_jax as cj
from cflow_jax import inference
from cflow_jax.monitor import features as mf
from cflow_jax.model.hmm import emission_log_likes
from cflow_jax.monitor.features import FEATURE_SETS, PRIOR_COUNT
from test_monitor import CONFIG, skill, skill_sets


@pytest.fixture(scope="module")
def data():
    d = skill_sets(3)
    train, ids, nm, nm_ids, test, test_nm = (d[k] for k in ("train", "ids", "nm", "nm_ids", "test", "test_nm"))
    model = cj.fit(CONFIG, train, jax.random.PRNGKey(0))
    return dict(train=train, ids=ids, nm=nm, nm_ids=nm_ids, test=test, test_nm=test_nm, model=model)


_LOG_FORWARD = jax.jit(inference.log_forward)


def _forward_numpy(model, demos):
    """Per-sequence log forward passes, one sequence at a time (no padding involved)."""
    out = []
    for seq in demos.to_sequences():
        ll = np.asarray(emission_log_likes(model, np.asarray(seq, np.float32)))
        fwd = _LOG_FORWARD(model.log_initial, model.log_transition, ll, len(seq))
        out.append((np.asarray(fwd.log_normalizers, np.float64), np.exp(np.asarray(fwd.log_predicted, np.float64))))
    return out


def test_progress_model_by_hand(data):
    model, train = data["model"], data["train"]
    passes = _forward_numpy(model, train)
    c = np.concatenate([p[0] for p in passes])
    w = np.concatenate([p[1] for p in passes])
    mu = (w.T @ c + PRIOR_COUNT * c.mean()) / (w.sum(0) + PRIOR_COUNT)
    var = ((w * (c[:, None] - mu) ** 2).sum(0) + PRIOR_COUNT * c.var()) / (w.sum(0) + PRIOR_COUNT)
    got = mf.fit_progress(model, train)
    chex.assert_shape([got.mean, got.spread], (CONFIG.num_states,))
    np.testing.assert_allclose(np.asarray(got.mean), mu, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(got.spread), np.maximum(np.sqrt(var), mf.MIN_SPREAD), rtol=1e-4, atol=1e-4)


def test_predictive_columns_by_hand(data):
    model, train, test = data["model"], data["train"], data["test_nm"]
    progress = mf.fit_progress(model, train)
    f = np.asarray(cj.monitor_features(model, test, "predictive", mf.Reference(progress=progress)))
    assert f.shape == (len(test), len(FEATURE_SETS["predictive"])) == (len(test), 5)
    thesis = np.asarray(cj.monitor_features(model, test))
    np.testing.assert_allclose(f[:, :2], thesis, rtol=1e-6)
    mu, sd = np.asarray(progress.mean, np.float64), np.asarray(progress.spread, np.float64)
    for r, (c, belief) in enumerate(_forward_numpy(model, test)):
        z = (c - belief @ mu) / np.sqrt(belief @ sd**2)
        np.testing.assert_allclose(f[r, 2:], [c.min(), c[-1], z.min()], rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(f[r, 0], c.mean(), rtol=1e-5, atol=1e-6)  # the mean predictive term is column 0


def test_progress_deviation_flags_a_detour(data):
    model, train, test = data["model"], data["train"], data["test"]
    seqs = test.to_sequences()
    detoured = []
    for s in seqs:
        s = s.copy()
        s[len(s) // 2] += [0.0, 1.0]  # one keyframe leaves the path mid-course
        detoured.append(s)
    reference = mf.fit_reference(model, train, "predictive")
    ok = np.asarray(cj.monitor_features(model, test, "predictive", reference))[:, 4]
    bad = np.asarray(cj.monitor_features(model, detoured, "predictive", reference))[:, 4]
    assert np.all(bad <= ok + 1e-5) and np.mean(bad < ok) >= 0.75 and bad.mean() < ok.mean() - 3.0


class FeatureJitTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_features_and_prefixes_pure(self):
        rng = np.random.default_rng(3)
        train, _ = skill(rng, [0, 1])
        model = cj.fit(CONFIG, train, jax.random.PRNGKey(0))
        demos = mf.prepare(model, train)
        negative = cj.fit(CONFIG, train.reversed(), jax.random.PRNGKey(0))
        for fs in FEATURE_SETS:
            progress = mf.fit_reference(model, train, fs, negative_model=negative, negatives=train.reversed())
            f = self.variant(mf.features_of, static_argnames="feature_set")(model, progress, demos, feature_set=fs)
            p = self.variant(mf.prefix_features_of, static_argnames="feature_set")(model, progress, demos, feature_set=fs)
            width = mf.num_columns(fs, model.num_features)
            chex.assert_shape(f, (len(train), width))
            chex.assert_shape(p, (len(train), demos.x.shape[1], width))
            chex.assert_tree_all_finite((f, p))
            np.testing.assert_allclose(np.asarray(f), np.asarray(mf.features_of(model, progress, demos, fs)), rtol=1e-6)
            last = np.asarray(p)[np.arange(len(train)), np.asarray(demos.lengths) - 1]
            np.testing.assert_allclose(last, np.asarray(f), rtol=1e-6)


@pytest.mark.parametrize("feature_set", ["thesis", "every"])  # "every" holds every column of every set
@pytest.mark.parametrize("predict_with", ["in-sample", "folds", "full", "calibrated"])
def test_online_prefix_features_equal_offline_features_of_the_prefix(data, feature_set, predict_with):
    model = data["model"]
    kwargs = dict(cross_fit=False) if predict_with == "in-sample" else dict(groups=(data["ids"], data["nm_ids"]), predict_with=predict_with)
    mon = cj.fit_monitor(model, data["train"], data["nm"], feature_set=feature_set, **kwargs)
    demos = data["test"].concatenate(data["test_nm"])
    res = cj.monitor_online(mon, demos)
    feats, lengths = np.asarray(res.features), np.asarray(demos.lengths)
    assert feats.shape == (len(demos), demos.max_length, mf.num_columns(feature_set, model.num_features))
    seqs = demos.to_sequences()
    for t in range(1, demos.max_length + 1):
        rows = np.flatnonzero(lengths >= t)
        prefix = cj.Demos.from_sequences([seqs[r][:t] for r in rows])
        np.testing.assert_allclose(feats[rows, t - 1], np.asarray(mon.scoring_features(prefix)), rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(np.asarray(res.decision)[rows, t - 1], np.asarray(mon.decision_function(prefix)), rtol=1e-4, atol=1e-4)
    if predict_with in ("in-sample", "full"):  # the model's own features, as monitor_features gives them
        whole = np.asarray(cj.monitor_features(model, demos, feature_set, mon.reference))
        np.testing.assert_allclose(feats[np.arange(len(demos)), lengths - 1], whole, rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(np.asarray(res.final_success), np.asarray(mon.predict(demos)))
    # the two-argument form with its own model is the same monitor
    np.testing.assert_allclose(np.asarray(cj.monitor_online(model, mon, demos).decision), np.asarray(res.decision), equal_nan=True)


def test_predictive_monitor_fits_and_stores_its_expectations(data):
    model = data["model"]
    mon = cj.fit_monitor(model, data["train"], data["nm"], feature_set="predictive", groups=(data["ids"], data["nm_ids"]))
    assert mon.feature_set == "predictive" and mon.weights.shape == (5,) and mon.info.features.shape[1] == 5
    for m, ref in zip(mon.fold_models, mon.fold_reference):  # each fold model's expectations fitted on its own positives
        chex.assert_shape([ref.progress.mean, ref.progress.spread], (m.num_states,))
        assert ref.goal is None
    np.testing.assert_allclose(np.asarray(mon.reference.progress.mean), np.asarray(mf.fit_progress(model, data["train"]).mean), rtol=1e-6)
    test, test_nm = data["test"], data["test_nm"]
    y = np.r_[np.ones(len(test), bool), np.zeros(len(test_nm), bool)]
    pred = np.r_[np.asarray(mon.predict(test)), np.asarray(mon.predict(test_nm))]
    assert cj.metrics.macro_f1(y, pred) >= 0.8


def test_feature_set_errors(data):
    model, train = data["model"], data["train"]
    with pytest.raises(ValueError, match="feature_set must be one of"):
        cj.monitor_features(model, train, "fancy")
    with pytest.raises(ValueError, match="feature_set must be one of"):
        cj.fit_monitor(model, train, "reversed", feature_set="fancy")
    with pytest.raises(ValueError, match="'1d' monitor thresholds the thesis score"):
        cj.fit_monitor(model, train, "reversed", features="1d", feature_set="predictive")
    mon = cj.fit_monitor(model, train, "reversed", feature_set="predictive")
    other = cj.fit(CONFIG, train, jax.random.PRNGKey(1))
    with pytest.raises(ValueError, match="bound to the model"):
        mon.predict(other, train)  # its expectations belong to its own model's states


def test_goal_gaussian_and_column_by_hand(data):
    from scipy.stats import multivariate_normal

    model, train, test = data["model"], data["train"], data["test_nm"]
    shift, scale = np.asarray(model.shift, np.float64), np.asarray(model.scale, np.float64)
    ends = np.stack([s[-1] for s in train.to_sequences()]).astype(np.float64)
    z = (ends - shift) / scale
    mu = z.mean(0)
    cov = ((z - mu).T @ (z - mu) + mf.GOAL_PRIOR_COUNT * np.eye(z.shape[1])) / (len(z) + mf.GOAL_PRIOR_COUNT)
    goal = mf.fit_goal(model, train)
    chex.assert_shape([goal.mean, goal.scale_tril], [(2,), (2, 2)])
    np.testing.assert_allclose(np.asarray(goal.mean), mu, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(goal.scale_tril) @ np.asarray(goal.scale_tril).T, cov, rtol=1e-4, atol=1e-6)
    f = np.asarray(cj.monitor_features(model, test, "all", mf.fit_reference(model, train, "all")))
    assert f.shape == (len(test), 6 + 2)
    density = multivariate_normal(shift + scale * mu, np.diag(scale) @ cov @ np.diag(scale))  # the goal in data units
    want = [density.logpdf(s[-1]) for s in test.to_sequences()]
    np.testing.assert_allclose(f[:, 5], want, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(f[:, :5], np.asarray(cj.monitor_features(model, test, "predictive", mf.fit_reference(model, train, "predictive"))), rtol=1e-6)
    g = np.asarray(cj.monitor_features(model, test, "goal", mf.fit_reference(model, train, "goal")))
    np.testing.assert_allclose(g, f[:, [0, 1, 5]], rtol=1e-6)
    # by dimension: each coordinate of the end under the goal's marginal, in data units
    sd = scale * np.sqrt(np.diag(cov))
    ends_test = np.stack([s[-1] for s in test.to_sequences()]).astype(np.float64)
    want_dims = -0.5 * (((ends_test - shift - scale * mu) / sd) ** 2 + np.log(2 * np.pi * sd**2))
    np.testing.assert_allclose(f[:, 6:], want_dims, rtol=1e-4, atol=1e-4)
    dims = np.asarray(cj.monitor_features(model, test, "goal_dims", mf.fit_reference(model, train, "goal_dims")))
    np.testing.assert_allclose(dims, f[:, [0, 1, 6, 7]], rtol=1e-6)
    assert mf.feature_names("goal_dims", 2)[2:] == ("goal_log_likelihood_0", "goal_log_likelihood_1")


def test_goal_columns_by_dimension_sum_to_a_diagonal_goal(data):
    """With a diagonal goal covariance the parts by dimension add up to the joint goal column."""
    model, test = data["model"], data["test"]
    goal = mf.GoalModel(mean=jax.numpy.asarray([0.3, -0.2]), scale_tril=jax.numpy.diag(jax.numpy.asarray([0.5, 2.0])))
    reference = mf.Reference(goal=goal)
    f = np.asarray(cj.monitor_features(model, test, "all", reference=mf.Reference(progress=mf.fit_progress(model, test), goal=goal)))
    np.testing.assert_allclose(f[:, 6:].sum(1), f[:, 5], rtol=1e-5)
    g = np.asarray(cj.monitor_features(model, test, "goal_dims", reference))
    np.testing.assert_allclose(g[:, 2:], f[:, 6:], rtol=1e-6)


def test_sets_by_dimension_need_the_dimension():
    assert mf.num_columns("goal_dims", 4) == 6 and mf.num_columns("all", 4) == 10 and mf.num_columns("thesis", 4) == 2
    assert mf.feature_names("goal") == FEATURE_SETS["goal"]  # a fixed-width set needs no dim
    with pytest.raises(ValueError, match="one column per data dimension"):
        mf.feature_names("all")


def test_goal_column_flags_an_execution_that_ends_beside_the_goal(data):
    model, train, test = data["model"], data["train"], data["test"]
    offset = []
    for s in test.to_sequences():
        s = s.copy()
        s[-1] += [0.3, -0.3]  # the last keyframe beside the goal; the path itself unchanged
        offset.append(s)
    reference = mf.fit_reference(model, train, "goal")
    ok = np.asarray(cj.monitor_features(model, test, "goal", reference))
    bad = np.asarray(cj.monitor_features(model, offset, "goal", reference))
    assert np.all(bad[:, 2] < ok[:, 2]) and bad[:, 2].max() < ok[:, 2].min()  # the goal column separates them all
    y = np.r_[np.ones(len(ok), bool), np.zeros(len(bad), bool)]
    assert cj.metrics.roc_auc(y, np.r_[ok[:, 2], bad[:, 2]]) == 1.0
    assert cj.metrics.roc_auc(y, np.r_[ok[:, :2].sum(1), bad[:, :2].sum(1)]) < 1.0  # the thesis' two do not
