"""The other baseline a user would pick: a random-convolution-kernel classifier (MiniRocket-style) with a ridge.

MiniRocket (Dempster, Schmidt and Webb, KDD 2021) turns a time series into the proportions of
positive values (PPV) of many fixed convolutions with learned biases, and a linear classifier
(ridge, its penalty chosen by leave-one-out) decides on them. Keyframe sequences are short (5 to
15 keyframes) and of different lengths, so this version, written in numpy, fixes what the
original leaves to the series' length:

* every sequence is standardised by the training successes' per-dimension mean and spread and
  extended to ``length`` = max(9, longest training sequence) keyframes by repeating its last one
  (an execution rests where it ends; a longer test sequence is cut there);
* MiniRocket's 84 kernels of length 9 (weights -1, and 2 at three of the nine positions), at
  dilation 1 (a longer dilation spans more than the sequence); each kernel sums its convolution
  over a random subset of the D dimensions (MiniRocket's multivariate form);
* ``biases_per_kernel`` biases per kernel: quantiles of that kernel's output on one random
  training sequence, at MiniRocket's low-discrepancy quantile positions; half of the kernels
  pad the sequence with zeros ("same" output), half do not ("valid");
* features PPV(C > b) over the output positions; the classifier: scikit-learn's
  ``RidgeClassifierCV`` on the standardised features, alphas 10^-3 .. 10^3 (as sktime's example).

decision(x) = the ridge's signed distance, >= 0 means success (scored like a monitor's decisions).
It needs no model, no K and no cross-fitting; ``cflow_jax.experiments.monitoring`` gives it the rows
of the model kind ``kernel-ridge``.
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import numpy as np

from cflow_jax.data.validation import as_demos
from cflow_jax.monitor.dtw import standardisation

__all__ = ["KernelRidge", "fit_kernel_ridge", "kernel_features"]

KERNEL_LENGTH = 9
_KERNELS = np.array([[2.0 if i in combo else -1.0 for i in range(KERNEL_LENGTH)] for combo in itertools.combinations(range(KERNEL_LENGTH), 3)])
"""(84, 9) MiniRocket's kernels."""


def _extended(demos, mean, scale, length: int) -> np.ndarray:
    """(R, length, D) standardised sequences, each extended by its last keyframe (or cut) to ``length``."""
    demos = as_demos(demos)
    x, lengths = np.asarray(demos.x, np.float64), np.asarray(demos.lengths)
    out = np.empty((len(lengths), length, x.shape[-1]))
    for r, n in enumerate(lengths):
        seq = (x[r, :n] - mean) / scale
        out[r] = seq[np.minimum(np.arange(length), n - 1)]
    return out


def _convolve(x: np.ndarray, channels: np.ndarray, pad: np.ndarray) -> list:
    """Per kernel k: (R, positions) the convolution of the channel sum over ``channels[k]``; zero
    padded ("same") where pad[k], else "valid"."""
    half = KERNEL_LENGTH // 2
    out = []
    for k, weights in enumerate(_KERNELS):
        signal = x[:, :, channels[k]].sum(axis=-1)  # (R, L)
        if pad[k]:
            signal = np.pad(signal, ((0, 0), (half, half)))
        windows = np.lib.stride_tricks.sliding_window_view(signal, KERNEL_LENGTH, axis=1)  # (R, positions, 9)
        out.append(windows @ weights)
    return out


def _ppv(x: np.ndarray, channels: np.ndarray, pad: np.ndarray, biases: np.ndarray) -> np.ndarray:
    """(R, 84 B): per kernel and bias, the share of output positions above the bias."""
    conv = _convolve(x, channels, pad)
    return np.concatenate([(c[:, :, None] > b[None, None, :]).mean(axis=1) for c, b in zip(conv, biases)], axis=1)


class KernelRidge(NamedTuple):
    """A fitted kernel classifier: the standardisation, the kernels' channels, padding and biases,
    the features' scaling and the ridge."""

    mean: np.ndarray
    scale: np.ndarray
    length: int
    channels: np.ndarray  # (84, D) bool
    pad: np.ndarray  # (84,) bool
    biases: np.ndarray  # (84, B)
    feature_mean: np.ndarray
    feature_scale: np.ndarray
    ridge: object

    def features(self, demos) -> np.ndarray:
        """(R, 84 B) PPV features."""
        return _ppv(_extended(demos, self.mean, self.scale, self.length), self.channels, self.pad, self.biases)

    def decision_function(self, demos) -> np.ndarray:
        """(R,) the ridge's signed distance; >= 0 means success."""
        z = (self.features(demos) - self.feature_mean) / self.feature_scale
        return np.asarray(self.ridge.decision_function(z), np.float64)

    def predict(self, demos) -> np.ndarray:
        """(R,) bool, True = success."""
        return self.decision_function(demos) >= 0


def kernel_features(demos, classifier: KernelRidge) -> np.ndarray:
    """The PPV features of ``demos`` under a fitted classifier's kernels. -> (R, 84 B)."""
    return classifier.features(demos)


def fit_kernel_ridge(positives, negatives, seed: int = 0, biases_per_kernel: int = 8) -> KernelRidge:
    """The kernel classifier of training successes against failures (Demos or lists of (T, D) arrays)."""
    from sklearn.linear_model import RidgeClassifierCV  # scikit-learn: the experiments' extra (pip install -e '.[dev]')

    positives, negatives = as_demos(positives), as_demos(negatives)
    if positives.x.shape[-1] != negatives.x.shape[-1]:
        raise ValueError(f"positives have {positives.x.shape[-1]} features and negatives {negatives.x.shape[-1]}: pass one D for both")
    rng = np.random.default_rng(seed)
    mean, scale = standardisation(positives)
    length = max(KERNEL_LENGTH, int(max(np.max(positives.lengths), np.max(negatives.lengths))))
    d = positives.x.shape[-1]
    channels = np.zeros((len(_KERNELS), d), bool)
    for k in range(len(_KERNELS)):  # MiniRocket's multivariate form: 2^U(0, log2(D + 1)) channels per kernel
        count = min(d, int(2 ** rng.uniform(0, np.log2(d + 1))))
        channels[k, rng.choice(d, size=max(1, count), replace=False)] = True
    pad = np.arange(len(_KERNELS)) % 2 == 0
    train = np.concatenate([_extended(positives, mean, scale, length), _extended(negatives, mean, scale, length)])
    labels = np.r_[np.ones(len(positives), bool), np.zeros(len(negatives), bool)]
    quantiles = (np.arange(1, biases_per_kernel + 1) * ((np.sqrt(5) + 1) / 2)) % 1  # MiniRocket's low-discrepancy positions
    example = train[rng.integers(len(train), size=len(_KERNELS))]
    biases = np.stack([np.quantile(c[k], quantiles) for k, c in enumerate(_convolve(example, channels, pad))])
    f = _ppv(train, channels, pad, biases)
    feature_mean, feature_scale = f.mean(axis=0), np.where(f.std(axis=0) > 0, f.std(axis=0), 1.0)
    ridge = RidgeClassifierCV(alphas=np.logspace(-3, 3, 10)).fit((f - feature_mean) / feature_scale, labels)
    return KernelRidge(mean, scale, length, channels, pad, biases, feature_mean, feature_scale, ridge)
