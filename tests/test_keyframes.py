"""Keyframes from dense trajectories (cflow_jax.data.keyframes): pauses, uniform, arc length, online."""

import chex
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import cflow_jax as cj
from cflow_jax.data.keyframes import DEFAULT_KEYFRAME_METHOD, KEYFRAME_METHODS, OnlineKeyframes, keyframe_demos, keyframes


@st.composite
def dwelling_reaches(draw):
    """(trajectory (T, D), waypoints (W, D)): smooth moves between waypoints, dwelling at each inner one."""
    dim = draw(st.integers(1, 3))
    num = draw(st.integers(3, 6))
    rng = np.random.default_rng(draw(st.integers(0, 2**31 - 1)))
    steps = rng.normal(size=(num - 1, dim))
    steps *= rng.uniform(0.6, 1.4, (num - 1, 1)) / np.linalg.norm(steps, axis=1, keepdims=True)
    waypoints = np.concatenate([np.zeros((1, dim)), np.cumsum(steps, axis=0)])
    move = draw(st.integers(15, 30))
    parts = [np.repeat(waypoints[:1], draw(st.integers(1, 10)), axis=0)]
    for i, (a, b) in enumerate(zip(waypoints[:-1], waypoints[1:])):
        s = 0.5 - 0.5 * np.cos(np.linspace(0, np.pi, move + 1)[1:])[:, None]
        dwell = draw(st.integers(1, 10)) if i == num - 2 else draw(st.integers(4, 15))
        parts += [a + s * (b - a), np.repeat(b[None], dwell, axis=0)]
    noise = draw(st.sampled_from([0.0, 1e-4]))
    return np.concatenate(parts) + rng.normal(0, noise, (sum(map(len, parts)), dim)), waypoints


@st.composite
def trajectories(draw, min_length=2):
    length = draw(st.integers(min_length, 60))
    dim = draw(st.integers(1, 4))
    rng = np.random.default_rng(draw(st.integers(0, 2**31 - 1)))
    return np.cumsum(rng.normal(size=(length, dim)), axis=0)


def _resampled_twice_as_fast(x: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    t2 = np.linspace(t[0], t[-1], 2 * len(t) - 1)
    return np.stack([np.interp(t2, t, x[:, d]) for d in range(x.shape[1])], axis=1), t2


@settings(max_examples=60, deadline=None)
@given(dwelling_reaches())
def test_pauses_recover_the_waypoints_where_the_demonstrator_dwelt(case):
    x, waypoints = case
    out = keyframes(x, "pauses")
    chex.assert_shape(out, (len(waypoints), x.shape[1]))
    np.testing.assert_allclose(out, waypoints, atol=1e-3)
    np.testing.assert_array_equal(out[[0, -1]], x[[0, -1]])


@settings(max_examples=40, deadline=None)
@given(dwelling_reaches(), st.floats(0.005, 0.1))
def test_keyframes_of_the_same_path_sampled_at_twice_the_rate_agree(case, dt):
    x, waypoints = case
    t = np.arange(len(x)) * dt
    x2, t2 = _resampled_twice_as_fast(x, t)
    for method in ("arc_length", "uniform"):
        np.testing.assert_allclose(keyframes(x2, method, 7, timestamps=t2), keyframes(x, method, 7, timestamps=t), atol=1e-9)
    pauses, pauses2 = keyframes(x, "pauses", timestamps=t), keyframes(x2, "pauses", timestamps=t2)
    chex.assert_equal_shape([pauses, pauses2])
    np.testing.assert_allclose(pauses2, pauses, atol=1e-3)


@settings(max_examples=60, deadline=None)
@given(trajectories(), st.integers(2, 20), st.sampled_from(KEYFRAME_METHODS))
def test_uniform_gives_exactly_k_rows_and_every_method_keeps_the_first_and_last_sample(x, k, method):
    uniform = keyframes(x, "uniform", k)
    chex.assert_shape(uniform, (k, x.shape[1]))
    out, times = keyframes(x, method, k, every=3, return_times=True)
    chex.assert_rank([out, times], [2, 1])
    chex.assert_equal_shape_prefix([out, times], 1)
    np.testing.assert_array_equal(out[0], x[0])
    np.testing.assert_array_equal(out[-1], x[-1])
    assert times[0] == 0 and times[-1] == len(x) - 1 and np.all(np.diff(times) >= 0)


def test_arc_length_spaces_keyframes_evenly_along_the_path_and_uniform_in_time():
    x = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0], [1.0, 0.0], [1.0, 3.0]])  # a dwell, then a longer leg
    np.testing.assert_allclose(keyframes(x, "arc_length", 5), [[0, 0], [1, 0], [1, 1], [1, 2], [1, 3]])
    np.testing.assert_allclose(keyframes(x, "uniform", 3, timestamps=[0, 1, 2, 3, 4]), [[0, 0], [1, 0], [1, 3]])
    np.testing.assert_allclose(keyframes(x, "uniform", 3, timestamps=[0, 1, 2, 3, 6]), [[0, 0], [1, 0], [1, 3]])
    np.testing.assert_allclose(keyframes(x, "every", every=3), x[[0, 3, 4]])


def test_pauses_with_num_keyframes_keeps_the_deepest_pauses():
    x = np.concatenate([np.linspace(0, 1, 20), [1.0] * 5, np.linspace(1, 2, 20), [2.0] * 2 + [2.001, 2.0],
                        np.linspace(2, 3, 20)])[:, None]
    assert keyframes(x, "pauses").shape == (4, 1)
    np.testing.assert_allclose(keyframes(x, "pauses", 3), [[0.0], [1.0], [3.0]])
    assert DEFAULT_KEYFRAME_METHOD == "pauses" and keyframes(x).shape == (4, 1)


def test_bad_input_raises_clear_errors():
    with pytest.raises(ValueError, match=r"shape \(T, D\).*x\[:, None\]"):
        keyframes(np.arange(5.0))
    with pytest.raises(ValueError, match="at least 2 samples"):
        keyframes(np.zeros((1, 3)))
    with pytest.raises(ValueError, match="unknown keyframe method 'peaks'; known: pauses, uniform, arc_length, every"):
        keyframes(np.zeros((5, 2)), "peaks")
    with pytest.raises(ValueError, match="NaN or inf.*sample 2"):
        keyframes(np.array([[0.0], [1.0], [np.nan]]))
    with pytest.raises(ValueError, match="strictly increasing"):
        keyframes(np.zeros((3, 1)), timestamps=[0, 1, 1])
    with pytest.raises(ValueError, match="num_keyframes must be an integer >= 2"):
        keyframes(np.zeros((3, 1)), "uniform", 1)
    with pytest.raises(ValueError, match="trajectory 1: .*NaN"):
        keyframe_demos([np.zeros((3, 1)), np.full((3, 1), np.nan)])


def test_keyframe_demos_gives_demos_with_ids():
    rng = np.random.default_rng(0)
    trajectories = [np.cumsum(rng.normal(size=(n, 2)), axis=0) for n in (30, 50, 40)]
    demos = cj.keyframe_demos(trajectories, "uniform", ids=["a", "b", "c"], num_keyframes=6)
    chex.assert_shape(demos.x, (3, 6, 2))
    assert demos.ids.tolist() == ["a", "b", "c"]
    np.testing.assert_allclose(demos.to_sequences()[1], keyframes(trajectories[1], "uniform", 6), rtol=1e-6)


def _online(x, selector, t=None):
    out = [k for i, row in enumerate(x) if (k := selector.push(row, None if t is None else t[i])) is not None]
    last = selector.finish()
    return np.array(out + ([] if last is None else [last]))


@settings(max_examples=40, deadline=None)
@given(dwelling_reaches())
def test_online_pauses_emit_the_offline_keyframes_one_sample_after_the_minimum(case):
    x, _ = case
    offline = keyframes(x, "pauses")
    np.testing.assert_allclose(_online(x, OnlineKeyframes.from_trajectories([x])), offline, atol=1e-3)
    if np.all(x[0] == x[1]):  # at rest without sensor noise, the speeds seen so far set the scale
        np.testing.assert_allclose(_online(x, OnlineKeyframes("pauses")), offline, atol=1e-3)


@settings(max_examples=30, deadline=None)
@given(trajectories(), st.integers(1, 12))
def test_online_every_matches_the_offline_selection(x, every):
    selector = OnlineKeyframes("every", every=every)
    np.testing.assert_array_equal(_online(x, selector), keyframes(x, "every", every=every))
    assert selector.push(x[0]) is not None  # finish() reset it: a new trajectory starts with a keyframe


def test_online_pause_is_emitted_when_the_speed_rises_again():
    selector = OnlineKeyframes("pauses", reference_speed=1.0)
    path = [0.0, 1.0, 2.0, 2.05, 2.05, 2.05, 3.0, 4.0]
    emitted = [selector.push([p], t=i) for i, p in enumerate(path)]
    assert [i for i, e in enumerate(emitted) if e is not None] == [0, 5]  # sample 4 (2.05), confirmed at 5
    np.testing.assert_array_equal(emitted[5], [2.05])
    with pytest.raises(ValueError, match="unknown online keyframe method"):
        OnlineKeyframes("uniform")
    with pytest.raises(ValueError, match="a time after"):
        selector.push([5.0], t=3)
