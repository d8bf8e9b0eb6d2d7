"""feature_set="auto": the monitor chooses its feature set by nested cross-validation."""

import chex
import jax
import numpy as np
import pytest

import cflow_jax as cj
from cflow_jax.monitor.feature_choice import AUTO_MARGIN, CANDIDATES, COMPUTED, choose_feature_set, columns
from cflow_jax.monitor.features import feature_names
from test_monitor import CONFIG, skill_sets


def _features(rng, informative: list[int], n=24):
    """(2n, 14 + 2) noise features of 2 folds (the columns of "every" for D = 2); the informative
    columns separate the classes."""
    labels = np.r_[np.ones(n, bool), np.zeros(n, bool)]
    f = rng.normal(size=(2 * n, 16))
    f[:, informative] += np.where(labels, 4.0, -4.0)[:, None]
    folds = np.tile(np.r_[np.zeros(n // 2, int), np.ones(n // 2, int)], 2)
    return f, labels, folds


def test_columns_name_every_set_inside_every():
    for dim in (1, 4):
        for name in CANDIDATES:
            assert [feature_names(COMPUTED, dim)[i] for i in columns(name, dim)] == list(feature_names(name, dim))


# 9: the goal under the model's own emission (path only); 14: the distance to the failures (dtw only);
# 10: the log-likelihood ratio (contrast only); 0: the thesis' first column (every candidate)
@pytest.mark.parametrize("informative, want", [([9], "path"), ([14], "dtw"), ([10], "contrast"), ([0], "contrast"), ([7], "contrast")])
def test_contrast_is_kept_unless_another_set_is_clearly_better(informative, want):
    f, y, folds = _features(np.random.default_rng(0), informative)
    choice = choose_feature_set(f, y, folds, l2=1e-2, dtype=None)
    assert choice.chosen == want and set(choice.scores) == set(CANDIDATES)
    assert choice.scores[want][0] == 1.0  # every held-out row right
    best = max(CANDIDATES, key=lambda n: choice.scores[n])
    assert choice.chosen == CANDIDATES[0] or choice.scores[want][0] > choice.scores[CANDIDATES[0]][0] + AUTO_MARGIN
    assert choice.chosen in (CANDIDATES[0], best)
    assert "nested macro-F1" in str(choice) and want in str(choice)


def test_choice_needs_two_folds_with_both_classes():
    f, y, _ = _features(np.random.default_rng(1), [5])
    with pytest.raises(ValueError, match="at least two demonstration folds"):
        choose_feature_set(f, y, np.zeros(len(y), int), l2=1e-2, dtype=None)
    with pytest.raises(ValueError, match="features of 'every' have 14 \\+ D columns"):
        choose_feature_set(f[:, :14], y, np.zeros(len(y), int), l2=1e-2, dtype=None)


@pytest.fixture(scope="module")
def data():
    d = skill_sets(5)
    return {**d, "model": cj.fit(CONFIG, d["train"], jax.random.PRNGKey(0))}


def test_auto_monitor_is_the_monitor_of_the_chosen_set(data, tmp_path):
    groups = (data["ids"], data["nm_ids"])
    mon = cj.fit_monitor(data["model"], data["train"], data["nm"], groups=groups)  # "auto" is the default
    assert mon.feature_set in CANDIDATES and set(mon.info.feature_scores) == set(CANDIDATES)
    scores = mon.info.feature_scores
    best = max(CANDIDATES, key=lambda n: (*scores[n], -CANDIDATES.index(n)))
    assert mon.feature_set == (best if scores[best][0] > scores[CANDIDATES[0]][0] + AUTO_MARGIN else CANDIDATES[0])
    assert mon.feature_choice.chosen == mon.feature_set and mon.feature_choice.scores == scores
    named = cj.fit_monitor(data["model"], data["train"], data["nm"], groups=groups, feature_set=mon.feature_set)
    test = data["test"].concatenate(data["test_nm"])
    np.testing.assert_allclose(np.asarray(mon.decision_function(test)), np.asarray(named.decision_function(test)), rtol=1e-5, atol=1e-5)
    # the auto monitor keeps every column's reference (one scoring program whichever set won); the parts
    # the chosen set uses are the named monitor's
    assert mon.computed == COMPUTED and named.computed is None and mon.scoring_set == COMPUTED
    for part in ("progress", "goal", "negative", "successes", "failures"):
        if getattr(named.reference, part, None) is not None:
            chex.assert_trees_all_close(getattr(mon.reference, part), getattr(named.reference, part))
    np.testing.assert_allclose(np.asarray(mon.scoring_features(test)), np.asarray(named.scoring_features(test)), rtol=1e-5, atol=1e-5)
    stream = mon.stream()  # streamed, the chosen columns of every prefix: the offline verdict at the end
    last = []
    for seq in test.to_sequences():
        stream.reset()
        last.append([stream.step(x) for x in seq][-1])
    np.testing.assert_allclose([o.p_success for o in last], mon.predict_proba(test), atol=1e-5)
    assert last[0].features.shape == (len(feature_names(mon.feature_set, test.x.shape[-1])),)
    online = cj.monitor_online(mon, test)
    np.testing.assert_allclose(np.asarray(online.probability)[np.arange(len(test)), np.asarray(test.lengths) - 1],
                               mon.predict_proba(test), atol=1e-5)
    cj.save(mon, tmp_path / "mon")
    back = cj.load(tmp_path / "mon")
    assert back.feature_set == mon.feature_set and back.info.feature_scores == mon.info.feature_scores
    assert str(back.feature_choice) == str(mon.feature_choice) and back.computed == COMPUTED
    np.testing.assert_array_equal(back.predict_proba(test), mon.predict_proba(test))
    assert named.feature_choice.named and named.feature_choice.scores is None


def test_auto_errors_say_what_to_pass(data):
    with pytest.raises(ValueError, match="cross-fitted folds: pass groups"):
        cj.fit_monitor(data["model"], data["train"], data["nm"], feature_set="auto")
    with pytest.raises(ValueError, match="features='2d'"):
        cj.fit_monitor(data["model"], data["train"], data["nm"], groups=(data["ids"], data["nm_ids"]), feature_set="auto", features="1d")
