"""cj.datasets.arc_goal_keyframes: a goal that is an arc, near-misses that end off it."""

import jax
import numpy as np
import pytest

import cflow_jax as cj
from cflow_jax.datasets import ARC_CENTRE, ARC_HALF_ANGLE, ARC_RADIUS, arc_goal_distance, arc_goal_keyframes


def _ends(demos):
    x, lengths = np.asarray(demos.x, np.float64), np.asarray(demos.lengths)
    return x[np.arange(len(lengths)), lengths - 1]


def test_successes_end_along_the_arc_and_near_misses_off_it():
    data = arc_goal_keyframes(0, num_demos=40, sequences_per_demo=2, noise=0.005)
    assert data.success.x.shape == data.near_miss.x.shape == (80, 8, 4) and data.shape == "arc_goal"
    np.testing.assert_array_equal(data.success_ids, np.repeat(np.arange(40), 2))
    np.testing.assert_array_equal(data.success_ids, data.near_miss_ids)
    ends, nm_ends = _ends(data.success), _ends(data.near_miss)
    assert np.all(np.abs(arc_goal_distance(ends[:, :2])) < 0.03)  # on the edge, up to the keyframe noise
    off = np.abs(arc_goal_distance(nm_ends[:, :2]))
    assert np.all((off > 0.04) & (off < 0.17))
    side = np.sign(arc_goal_distance(nm_ends[:, :2]))
    assert 0.2 < np.mean(side > 0) < 0.8  # inside and outside the table
    angle = np.arctan2(ends[:, 1] - ARC_CENTRE[1], ends[:, 0] - ARC_CENTRE[0]) + np.pi / 2
    assert np.all(np.abs(angle) <= ARC_HALF_ANGLE + 0.05) and np.ptp(angle) > ARC_HALF_ANGLE  # spread along the arc
    assert np.all(np.abs(ends[:, 2:]) < 0.05)  # at rest at the end (minimum jerk)
    lengths = np.asarray(data.success.lengths)
    assert lengths.min() >= 5 and lengths.max() <= 8
    starts = np.asarray(data.success.x)[:, 0, :2]
    assert np.all(np.linalg.norm(starts, axis=1) < 0.1)


def test_deterministic_under_the_key_and_split_by_demonstration():
    a, b = arc_goal_keyframes(jax.random.PRNGKey(3)), arc_goal_keyframes(jax.random.PRNGKey(3))
    np.testing.assert_array_equal(np.asarray(a.success.x), np.asarray(b.success.x))
    assert not np.array_equal(np.asarray(a.success.x), np.asarray(arc_goal_keyframes(4).success.x))
    train, test = cj.datasets.train_test_split(a, jax.random.PRNGKey(0), train_fraction=20 / 60)
    assert len(np.unique(train.success_ids)) == 20 and not set(train.success_ids) & set(test.success_ids)
    np.testing.assert_array_equal(train.success_ids, train.near_miss_ids)


@pytest.mark.parametrize("kwargs, match", [(dict(num_demos=1), "num_demos"), (dict(sequences_per_demo=0), "sequences_per_demo"),
                                           (dict(offset_range=(0.2, 0.1)), "offset_range"), (dict(min_keyframes=1), "min_keyframes"),
                                           (dict(noise=-1.0), "noise")])
def test_bad_arguments_say_which(kwargs, match):
    with pytest.raises(ValueError, match=match):
        arc_goal_keyframes(0, **kwargs)


def test_radius_constant():
    assert ARC_RADIUS == 0.5 and arc_goal_distance(np.array(ARC_CENTRE) + [ARC_RADIUS, 0.0]) == pytest.approx(0.0)
