"""The disjoint-cluster toy data of cflow_jax.data.toy."""

import jax
import numpy as np
import pytest

from cflow_jax.data.toy import TOY_GAP_REGION, gap_fraction, toy_clusters


def test_shapes_and_cluster_assignment():
    demos, states, middle = toy_clusters(jax.random.PRNGKey(0), num_sequences=400)
    x = np.asarray(demos.x)
    assert x.shape == (400, 3, 2) and states.shape == (400, 3) and middle.shape == (400,)
    np.testing.assert_array_equal(np.asarray(demos.lengths), 3)
    np.testing.assert_array_equal(states, np.tile([0, 1, 2], (400, 1)))
    assert set(np.unique(middle)) == {0, 1}
    assert 0.4 < middle.mean() < 0.6
    # each keyframe lies near its own cluster center
    np.testing.assert_allclose(x[:, 0].mean(0), [-3, 0], atol=0.1)
    np.testing.assert_allclose(x[:, 2].mean(0), [3, 0], atol=0.1)
    np.testing.assert_allclose(x[middle == 0, 1].mean(0), [0, 1.5], atol=0.1)
    np.testing.assert_allclose(x[middle == 1, 1].mean(0), [0, -1.5], atol=0.1)
    np.testing.assert_allclose(x[:, 0].std(0), [0.3, 0.3], rtol=0.2)
    assert np.all(np.sign(x[:, 1, 1]) == np.where(middle == 0, 1, -1))
    assert gap_fraction(x) < 0.01


def test_keyframes_per_state_and_parameters():
    key = jax.random.PRNGKey(3)
    demos, states, middle = toy_clusters(key, num_sequences=50, keyframes_per_state=2, std=0.01, right=(10.0, 0.0))
    x = np.asarray(demos.x)
    assert x.shape == (50, 6, 2)
    np.testing.assert_array_equal(states[0], [0, 0, 1, 1, 2, 2])
    np.testing.assert_allclose(x[:, 4:], np.broadcast_to([10.0, 0.0], (50, 2, 2)), atol=0.1)
    centers = np.where(middle[:, None] == 0, [0, 1.5], [0, -1.5])
    np.testing.assert_allclose(x[:, 2], centers, atol=0.1)
    np.testing.assert_allclose(x[:, 3], centers, atol=0.1)  # same middle cluster for the whole sequence
    again = toy_clusters(key, num_sequences=50, keyframes_per_state=2, std=0.01, right=(10.0, 0.0))[0]
    np.testing.assert_array_equal(np.asarray(again.x), x)
    other = toy_clusters(jax.random.PRNGKey(4), num_sequences=50, keyframes_per_state=2, std=0.01)[0]
    assert not np.allclose(np.asarray(other.x[:, :2]), x[:, :2])


def test_gap_fraction_hand_made_points():
    assert TOY_GAP_REGION.x_min < 0 < TOY_GAP_REGION.x_max and TOY_GAP_REGION.y_min < 0 < TOY_GAP_REGION.y_max
    points = np.array([[0.0, 0.0], [0.5, -0.5], [0.0, 1.5], [-3.0, 0.0], [0.0, 0.7], [0.6, 0.0], [-0.59, 0.59], [3, 0]])
    assert gap_fraction(points) == pytest.approx(3 / 8)
    assert gap_fraction(points[:1]) == 1.0
    assert gap_fraction(points[2:4]) == 0.0
    with pytest.raises(ValueError):
        gap_fraction(np.zeros((4, 3)))
    with pytest.raises(ValueError):
        gap_fraction(np.zeros((0, 2)))


def test_bad_arguments():
    with pytest.raises(ValueError):
        toy_clusters(jax.random.PRNGKey(0), num_sequences=0)
    with pytest.raises(ValueError):
        toy_clusters(jax.random.PRNGKey(0), keyframes_per_state=0)
