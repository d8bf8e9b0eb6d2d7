"""The model kinds the experiments compare, by name, and the hmmlearn reference."""

from __future__ import annotations

import functools
import warnings
from typing import Callable

import jax
import numpy as np

from cflow_jax._utils.process_state import SWAP_LOCK
from cflow_jax.emissions.base import HMMConfig
from cflow_jax.emissions.flow import CFlowHMMConfig
from cflow_jax.emissions.gaussian import GaussianHMMConfig
from cflow_jax.emissions.genhmm import GenHMMConfig

MODEL_KINDS: dict[str, Callable[[int], HMMConfig]] = {
    "hmm": lambda k: GaussianHMMConfig(num_states=k),
    "genhmm-2": lambda k: GenHMMConfig(num_states=k, num_components=2),
    "genhmm-5": lambda k: GenHMMConfig(num_states=k, num_components=5),
    "cflow": lambda k: CFlowHMMConfig(num_states=k),
    "cflow-fixed": lambda k: CFlowHMMConfig(num_states=k, capacity="fixed"),
    "cflow-thesis": lambda k: CFlowHMMConfig(num_states=k, base="standard", capacity="fixed"),
    "cflow-mix": lambda k: CFlowHMMConfig(num_states=k, base_components=2),
}

REFERENCE_KINDS = ("hmmlearn", "knn-dtw", "kernel-ridge")
"""Outside references: hmmlearn's GaussianHMM (a goal model), and 1-NN with DTW on the labelled
training executions (``cflow_jax.experiments.knn_dtw``), which fits no goal model."""
MODEL_FREE_KINDS = ("knn-dtw", "kernel-ridge")

ALL_KINDS = tuple(MODEL_KINDS) + REFERENCE_KINDS


def model_config(kind: str, num_states: int) -> HMMConfig:
    if kind not in MODEL_KINDS:
        raise ValueError(f"unknown model kind {kind!r}; choose from {sorted(MODEL_KINDS)}")
    return MODEL_KINDS[kind](num_states)


def chooses_capacity(kind: str) -> bool:
    """Whether the kind's config chooses its capacity on held-out demos (capacity="auto")."""
    return kind in MODEL_KINDS and model_config(kind, 2).chooses_capacity


def check_kinds(kinds) -> tuple[str, ...]:
    kinds = tuple(kinds)
    bad = [k for k in kinds if k not in ALL_KINDS]
    if bad:
        raise ValueError(f"unknown model kinds {bad}; choose from {list(ALL_KINDS)}")
    return kinds


def fit_hmmlearn(demos, num_states: int, seed: int, n_iter: int = 100):
    """hmmlearn's GaussianHMM (full covariance, its own defaults) on the same demos, converted
    to a cj Gaussian HMM; end probabilities by our closed form (mean of p(s_T | x)).

    Returns the model, or None when hmmlearn fails (it does on small data: "transmat_ rows
    must sum to 1", non positive-definite covariances).
    """
    import cflow_jax as cj
    from hmmlearn.hmm import GaussianHMM

    seqs = demos.to_sequences()
    x = np.concatenate(seqs)
    lengths = [len(s) for s in seqs]
    try:
        with SWAP_LOCK, warnings.catch_warnings():  # catch_warnings swaps the process' filters
            warnings.simplefilter("ignore")
            ref = GaussianHMM(n_components=num_states, covariance_type="full", n_iter=n_iter, random_state=seed)
            ref.fit(x, lengths)
            model = cj.gaussian_hmm(ref.startprob_, ref.transmat_, ref.means_, ref.covars_)
    except (ValueError, np.linalg.LinAlgError):
        return None
    post = np.asarray(cj.posteriors(model, demos), np.float64)
    last = post[np.arange(len(seqs)), np.array(lengths) - 1]
    end = last.mean(0)
    if not np.all(np.isfinite(end)) or end.sum() <= 0:
        return None
    return cj.gaussian_hmm(ref.startprob_, ref.transmat_, ref.means_, ref.covars_, end_probs=end / end.sum())


class FittedOverK:
    """One model per K of one kind on one training set, scored in one program per data set.

    models: {K: HMM or None (a failed fit)}; sweep: the SweepResult behind them (our kinds).
    feature_set: a name of FEATURE_SETS; a set's Reference (progress expectations, goal
    Gaussian) is fitted on ``train``, the demos the models were fitted on.
    """

    def __init__(self, models: dict, sweep=None, feature_set: str = "thesis", train=None):
        from cflow_jax.monitor.features import fit_reference, needs_reference

        self.models = models
        self.sweep = sweep
        self.feature_set = feature_set
        self.reference = None
        if needs_reference(feature_set):
            self.reference = {k: None if m is None else fit_reference(m, train, feature_set) for k, m in models.items()}

    def features(self, demos) -> dict:
        """{K: (R, F) monitoring features, or None for a failed fit}."""
        from cflow_jax.monitor.features import numpy_features
        from cflow_jax.monitor.fit import features_core, monitor_features

        if self.reference is not None:
            return {k: None if m is None else numpy_features(m, self.reference[k], demos, self.feature_set) for k, m in self.models.items()}
        if self.sweep is None:
            return {k: None if m is None else np.asarray(monitor_features(m, demos), np.float64) for k, m in self.models.items()}
        # Every member at once: the padded members share shapes, so one compiled program
        # scores them all (a model per K would compile once per K and per data shape).
        models = self.sweep.models
        demos = cj_demos(demos, models.shift.dtype)
        stacked = _stacked_features()(models, demos)
        stacked = np.asarray(stacked, np.float64)
        return {k: stacked[i, 0] for i, k in enumerate(self.sweep.num_states)}


@functools.lru_cache(maxsize=None)
def _stacked_features():
    """features_core vmapped over the (K, seed) member axes, compiled once per data shape."""
    from cflow_jax.monitor.fit import features_core

    return jax.jit(jax.vmap(jax.vmap(features_core, (0, None)), (0, None)))


def cj_demos(demos, dtype):
    from cflow_jax.data.demos import Demos
    from cflow_jax.data.validation import as_demos

    demos = as_demos(demos)
    return Demos(x=jax.numpy.asarray(demos.x, dtype), lengths=demos.lengths)


def fit_over_k(kind: str, demos, num_states, seed: int, progress: bool = False, groups=None, like=None, feature_set: str = "thesis") -> FittedOverK:
    """One model per K: our kinds by one ``cj.sweep`` program, hmmlearn by its own loop.

    groups: the demo id of every sequence (flow kinds choose their capacity on held-out demos).
    like: {K: model}: refit each K with that model's config (e.g. the capacity level a model
        fitted on all training demos chose), so that cross-fitting folds refit the same model.
    """
    import cflow_jax as cj

    num_states = tuple(int(k) for k in num_states)
    if kind in MODEL_FREE_KINDS:
        raise ValueError(f"{kind!r} fits no goal model: it has no K (cflow_jax.experiments.knn_dtw, kernel_classifier)")
    if kind == "hmmlearn":
        return FittedOverK({k: fit_hmmlearn(demos, k, seed) for k in num_states}, feature_set=feature_set, train=demos)
    if like is not None:
        key = jax.random.PRNGKey(seed)
        models = {k: None if like[k] is None else cj.fit(like[k].config, demos, key=key) for k in num_states}
        return FittedOverK(models, feature_set=feature_set, train=demos)
    cfg = model_config(kind, max(num_states))
    groups = groups if cfg.chooses_capacity else None
    res = cj.sweep(cfg, demos, num_states=num_states, seeds=(seed,), progress=progress, groups=groups)
    return FittedOverK({k: res.model(num_states=k, seed=seed) for k in num_states}, res, feature_set=feature_set, train=demos)
