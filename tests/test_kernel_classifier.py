"""The random-convolution-kernel baseline (cflow_jax.experiments.kernel_classifier): MiniRocket's kernels,
the PPV features by hand, and a classifier that separates what differs in its way."""

import numpy as np
import pytest

import cflow_jax as cj
from cflow_jax.experiments import kernel_classifier as kc


def _reaches(rng, n, bump):
    out = []
    for _ in range(n):
        t = int(rng.integers(6, 12))
        s = np.linspace(0, 1, t)
        out.append(np.stack([s, bump * np.sin(np.pi * s)], 1) + rng.normal(0, 0.02, (t, 2)))
    return out


def test_minirockets_kernels():
    assert kc._KERNELS.shape == (84, 9)
    assert np.all((kc._KERNELS == 2).sum(axis=1) == 3) and np.all(kc._KERNELS.sum(axis=1) == 0)  # 3 x 2 - 6 x 1
    assert len({tuple(k) for k in kc._KERNELS}) == 84


def test_features_by_hand_and_a_separating_classifier():
    rng = np.random.default_rng(0)
    pos, neg = _reaches(rng, 10, 0.3), _reaches(rng, 10, -0.3)
    clf = kc.fit_kernel_ridge(pos, neg, biases_per_kernel=4)
    f = clf.features(pos)
    assert f.shape == (10, 84 * 4) and np.all((f >= 0) & (f <= 1))
    # kernel 0, bias 0 of the first sequence by hand: standardised, extended by its last keyframe, convolved
    x = (pos[0] - clf.mean) / clf.scale
    x = x[np.minimum(np.arange(clf.length), len(x) - 1)][:, clf.channels[0]].sum(axis=1)
    if clf.pad[0]:
        x = np.pad(x, 4)
    conv = np.array([x[i:i + 9] @ kc._KERNELS[0] for i in range(len(x) - 8)])
    assert f[0, 0] == pytest.approx(np.mean(conv > clf.biases[0, 0]))
    test_pos, test_neg = _reaches(rng, 10, 0.3), _reaches(rng, 10, -0.3)
    d = clf.decision_function(cj.Demos.from_sequences(test_pos + test_neg))
    assert cj.metrics.macro_f1(np.r_[np.ones(10, bool), np.zeros(10, bool)], d >= 0) == 1.0
    np.testing.assert_array_equal(clf.predict(test_pos), clf.decision_function(test_pos) >= 0)
    again = kc.fit_kernel_ridge(pos, neg, biases_per_kernel=4)
    np.testing.assert_array_equal(again.decision_function(test_pos), clf.decision_function(test_pos))  # deterministic under the seed
    with pytest.raises(ValueError, match="one D for both"):
        kc.fit_kernel_ridge(pos, [s[:, :1] for s in neg])
