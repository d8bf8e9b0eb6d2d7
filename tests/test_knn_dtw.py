"""The 1-NN DTW baseline against a brute-force DTW recursion in pure Python."""

import functools

import numpy as np
import pytest

from cflow_jax.experiments.knn_dtw import dtw_distances, fit_knn_dtw


def _brute_dtw(a, b) -> float:
    """sqrt of the smallest summed squared-Euclidean cost over warping paths, by plain recursion."""

    @functools.lru_cache(maxsize=None)
    def acc(i, j):
        cost = sum((float(u) - float(v)) ** 2 for u, v in zip(a[i], b[j]))
        if i == 0 and j == 0:
            return cost
        prev = [acc(p, q) for p, q in ((i - 1, j), (i, j - 1), (i - 1, j - 1)) if p >= 0 and q >= 0]
        return cost + min(prev)

    return acc(len(a) - 1, len(b) - 1) ** 0.5


def _sequences(rng, n, offset=0.0, dim=3):
    return [rng.normal(size=(int(t), dim)) * np.array([1.0, 10.0, 0.1]) + offset for t in rng.integers(1, 8, size=n)]


def _padded(seqs):
    x = np.zeros((len(seqs), max(len(s) for s in seqs), seqs[0].shape[1]))
    for r, s in enumerate(seqs):
        x[r, : len(s)] = s
    return x, np.array([len(s) for s in seqs])


def test_dtw_distances_equal_the_brute_force_recursion(rng):
    a, b = _sequences(rng, 5), _sequences(rng, 4)
    (xa, la), (xb, lb) = _padded(a), _padded(b)
    got = dtw_distances(xa, la, xb, lb)
    want = np.array([[_brute_dtw(p, q) for q in b] for p in a])
    assert got.shape == (5, 4)
    np.testing.assert_allclose(got, want, rtol=1e-12)
    self_dist = dtw_distances(xa, la, xa, la)
    np.testing.assert_allclose(np.diag(self_dist), 0.0, atol=1e-12)
    np.testing.assert_allclose(self_dist, self_dist.T, rtol=1e-12)


def test_decisions_are_the_nearest_neighbours_on_standardised_keyframes(rng):
    pos, neg = _sequences(rng, 4), _sequences(rng, 3, offset=1.0)
    test = _sequences(rng, 6, offset=0.5)
    knn = fit_knn_dtw(pos, neg)
    keyframes = np.concatenate(pos)
    mean, std = keyframes.mean(0), keyframes.std(0)
    z = [(s - mean) / std for s in pos], [(s - mean) / std for s in neg], [(s - mean) / std for s in test]
    want = np.array([min(_brute_dtw(t, n) for n in z[1]) - min(_brute_dtw(t, p) for p in z[0]) for t in z[2]])
    got = knn.decision_function(test)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)  # the sequences pass through float32 Demos
    assert np.array_equal(knn.predict(test), want >= 0)
    assert np.all(knn.predict(pos)) and not np.any(knn.predict(neg))  # each training sequence is its own neighbour


def test_bad_input_says_what_to_pass(rng):
    with pytest.raises(ValueError, match="one D"):
        fit_knn_dtw(_sequences(rng, 2), [np.zeros((3, 2))])
    knn = fit_knn_dtw(_sequences(rng, 2), _sequences(rng, 2))
    with pytest.raises(ValueError, match="fitted on 3"):
        knn.decision_function([np.zeros((3, 2))])
    with pytest.raises(ValueError, match="one length per sequence"):
        dtw_distances(np.zeros((2, 3, 1)), [3], np.zeros((1, 3, 1)), [3])
