"""The verdict's anchor on the successes (cflow_jax.monitor.anchor): the t bound by hand, the p-value,
nested decisions, and failures subtler than the training ones caught from the public API."""

import numpy as np
import pytest
from scipy import stats

import cflow_jax as cj
from cflow_jax.monitor import anchor as anchor_mod
from cflow_jax.monitor.classifier import fit_rule, nested_decisions
from cflow_jax.monitor.one_model import fit_monitor_from_features


def test_the_bound_by_hand():
    d = np.array([5.0, 6.0, 4.0, 7.0, 5.5, 6.5, -3.0, -4.0])
    y = np.array([1, 1, 1, 1, 1, 1, 0, 0], bool)
    folds = np.array([0, 0, 1, 1, 2, 2, 0, 1])
    shift, mean, spread, n = anchor_mod.anchor_statistics(d, y, folds, 0.05)
    worst = np.array([5.0, 4.0, 5.5])  # each fold's worst success
    level = worst.mean() - stats.t.ppf(0.95, 2) * worst.std(ddof=1) * np.sqrt(1 + 1 / 3)
    assert n == 3 and mean == pytest.approx(worst.mean()) and spread == pytest.approx(worst.std(ddof=1))
    assert shift == pytest.approx(max(0.0, level))
    # the classifier's own boundary above the bound: no shift
    assert anchor_mod.anchor_statistics(d - 10, y, folds, 0.05)[0] == 0.0
    # one fold of successes, or no alpha: no anchor
    assert anchor_mod.anchor_statistics(d, y, np.where(y, 0, 1), 0.05) is None
    assert anchor_mod.anchor_statistics(d, y, folds, None) is None
    with pytest.raises(ValueError, match="anchor_alpha must lie in"):
        anchor_mod.anchor_statistics(d, y, folds, 0.7)
    # a spread below the floor is floored
    flat = np.where(y, 5.0, -3.0)
    assert anchor_mod.anchor_statistics(flat, y, folds, 0.05)[2] == anchor_mod.MIN_ANCHOR_SPREAD


def _separable(rng, n_folds=6, per_fold=3):
    """Successes around +3 and far failures around -6 in 2 columns, dealt to folds."""
    pos = rng.normal(3.0, 0.3, size=(n_folds * per_fold, 2))
    neg = rng.normal(-6.0, 0.3, size=(n_folds * per_fold, 2))
    folds = np.r_[np.repeat(np.arange(n_folds), per_fold), np.repeat(np.arange(n_folds), per_fold)]
    return pos, neg, folds


def test_the_anchor_moves_the_boundary_to_the_successes_and_the_p_value_matches(rng):
    pos, neg, folds = _separable(rng)
    plain = fit_monitor_from_features(pos, neg, feature_set="thesis", folds=folds, anchor_alpha=None)
    mon = fit_monitor_from_features(pos, neg, feature_set="thesis", folds=folds)
    assert plain.anchor is None and mon.anchor is not None and float(mon.anchor.shift) > 0
    # a failure between the classes: the plain rule calls it a success, the anchored one a failure
    between = np.array([[0.5, 0.5]])
    assert float(plain.decide(between)[0]) > 0 and float(mon.decide(between)[0]) < 0
    # the training successes still pass, and the verdict is the probability at one half
    train_d = np.asarray(mon.decide(pos))
    assert np.all(train_d >= 0)
    p = np.asarray(mon.probability(mon.decide(np.r_[pos, between, neg])))
    np.testing.assert_array_equal(p >= 0.5, np.asarray(mon.decide(np.r_[pos, between, neg])) >= 0)
    # the p-value is the t model of the folds' worst successes: below alpha exactly where the anchor rejects
    a = mon.anchor
    grid = np.linspace(-3.0, 3.0, 60)
    pv = anchor_mod.anchor_p_values(a, grid)
    assert np.all(np.diff(pv) > 0)
    np.testing.assert_array_equal(pv < a.alpha, grid < 0)  # shifted decisions: the anchor's level is at 0


def test_nested_decisions_carry_each_rules_own_anchor(rng):
    pos, neg, folds = _separable(rng)
    f, y = np.r_[pos, neg], np.r_[np.ones(len(pos), bool), np.zeros(len(neg), bool)]
    plain = nested_decisions(f, y, folds, 1e-2, np.float32)
    anchored = nested_decisions(f, y, folds, 1e-2, np.float32, anchor_alpha=0.05)
    for fold in range(6):
        train = folds != fold
        rule = fit_rule("2d", f[train], y[train], 1e-2, np.float32)
        shift = anchor_mod.anchor_statistics(rule.decide(f[train]), y[train], folds[train], 0.05)[0]
        np.testing.assert_allclose(anchored[folds == fold], plain[folds == fold] - shift, rtol=1e-6, atol=1e-6)


def _reach(rng, stop=1.0, bump=0.15):
    """A 3-D reach over a bump, keyframes of position and velocity (the tests' own, not a check's)."""
    t = int(rng.integers(6, 13))
    s = np.linspace(0.0, stop, t)
    pts = s[:, None] * np.array([0.6, 0.2, 0.4]) + bump * np.sin(np.pi * s)[:, None] * np.array([0.0, 0.894, -0.447])
    pts = pts + rng.normal(0, 0.01, (t, 3))
    return np.concatenate([pts, np.gradient(pts, axis=0) * t / 8.0], 1)


def test_failures_subtler_than_the_training_ones_are_caught_and_new_successes_pass():
    rng = np.random.default_rng(3)
    pos = cj.Demos.from_sequences([_reach(rng) for _ in range(8)], ids=np.arange(8))
    neg = cj.Demos.from_sequences([_reach(rng, stop=rng.uniform(0.5, 0.7)) for _ in range(4)] + [_reach(rng, bump=-0.25) for _ in range(4)],
                                  ids=100 + np.arange(8))
    new = cj.Demos.from_sequences([_reach(rng) for _ in range(20)])
    subtle = cj.Demos.from_sequences([_reach(rng, stop=rng.uniform(0.82, 0.92)) for _ in range(10)] + [_reach(rng, bump=-0.05) for _ in range(10)])
    model = cj.fit(cj.GaussianHMMConfig(num_states=5), pos, key=0)
    mon = cj.fit_monitor(model, pos, neg, feature_set="contrast")
    plain = cj.fit_monitor(model, pos, neg, feature_set="contrast", anchor_alpha=None)
    caught = lambda m, d: float(np.mean(~np.asarray(m.predict(d))))  # noqa: E731
    assert caught(plain, subtle) < 0.3  # the classifier alone puts its boundary midway: most pass
    assert caught(mon, subtle) >= 0.75 and caught(mon, new) <= 0.1
    pv = mon.p_value(subtle.concatenate(new))
    assert pv.shape == (40,) and np.all((pv >= 0) & (pv <= 1)) and np.median(pv[20:]) > np.median(pv[:20])
    with pytest.raises(ValueError, match="no anchor"):
        plain.p_value(new)
