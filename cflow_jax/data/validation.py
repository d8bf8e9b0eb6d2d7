"""Checks of user input at the public boundary (data, integers, keys) and of fit results.

Inside jit, data are trusted.
"""

from __future__ import annotations

import warnings

import numpy as np

from cflow_jax.data.checks import _is_array, check_sequences, is_integer  # noqa: F401 (re-exported)
from cflow_jax.data.demos import Demos, as_demos, check_ids  # noqa: F401 (re-exported)


def check_int(value, name: str, minimum: int | None = None) -> int:
    """value as a Python int (numpy integers accepted), or a ValueError naming ``name``."""
    if not is_integer(value):
        raise ValueError(f"{name} must be an integer; got {value!r} ({type(value).__name__})")
    value = int(value)
    if minimum is not None and value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}; got {value}")
    return value


def key_data(key):
    """A PRNGKey, raw (uint32 array) or typed, as its raw key data (a jax array)."""
    import jax
    import jax.numpy as jnp

    return jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else jnp.asarray(key)


def as_key(key, name: str = "key"):
    """A PRNGKey from an int seed (PRNGKey(seed)), a PRNGKey / typed key array, or None (PRNGKey(0))."""
    import jax
    import jax.numpy as jnp

    if key is None:
        return jax.random.PRNGKey(0)
    if is_integer(key):
        return jax.random.PRNGKey(int(key))
    if _is_array(key):
        dtype = getattr(key, "dtype", None)
        if jnp.issubdtype(dtype, jax.dtypes.prng_key):
            if key.shape == ():
                return key
        elif np.dtype(dtype) == np.uint32 and key.ndim == 1 and key.shape[0] in (2, 4):
            return jnp.asarray(key)
        elif np.issubdtype(np.dtype(dtype), np.integer) and key.shape == ():
            return jax.random.PRNGKey(int(key))
    shape = getattr(key, "shape", None)
    raise ValueError(
        f"{name} must be an int seed (e.g. {name}=0) or one jax.random.PRNGKey(seed); "
        f"got {type(key).__name__}" + (f" of shape {tuple(shape)}" if shape is not None else f" {key!r}")
    )


def check_num_states(num_states: int, demos=None) -> None:
    if not is_integer(num_states) or num_states < 1:
        raise ValueError(f"num_states must be an integer >= 1; got {num_states!r}")
    if demos is not None:
        total = int(np.sum(np.asarray(demos.lengths)))
        if total < num_states:
            raise ValueError(
                f"num_states={num_states} is larger than the {total} keyframes in the training data: "
                "use fewer states or more demonstrations"
            )


class MoreStatesThanKeyframesWarning(UserWarning):
    """A model with more hidden states than the longest training sequence has keyframes."""


def warn_states_beyond_keyframes(num_states: int, demos) -> None:
    """Warns when num_states exceeds every training sequence's number of keyframes.

    Not an error: the thesis' own grid (K up to 9 on LASA draws of 5 to 8 keyframes) does
    it, and demonstrations that pass different states can use more states together than
    any one of them visits. But no sequence can then pass through every state, and with
    demonstrations that all go one way the extra states are fitted on scraps."""
    longest = int(np.max(np.asarray(demos.lengths)))
    if num_states > longest:
        warnings.warn(
            f"num_states={num_states} is more than the {longest} keyframes of the longest training sequence: no "
            "sequence passes through every state (a Viterbi path of a new one visits at most its own length), so "
            "unless the demonstrations pass different states, the extra states are fitted on few keyframes; use "
            f"num_states <= {longest} for demonstrations that all go one way",
            MoreStatesThanKeyframesWarning,
            stacklevel=3,
        )


def demo_groups(groups, demos) -> np.ndarray | None:
    """The demonstration id of every sequence: ``groups`` (R,) when given, else ``demos.ids`` (or None)."""
    if groups is None:
        return demos.ids
    return check_ids(groups, len(demos), "groups")


def fit_key(model):
    """The key ``cj.fit`` recorded in ``model.info`` (PRNGKey data), or None."""
    return getattr(getattr(model, "info", None), "key", None)


def check_feature_dim(model_dim: int, demos) -> None:
    if demos.num_features != model_dim:
        raise ValueError(
            f"the demos have {demos.num_features} features but the model was fitted on {model_dim}: "
            "apply the same feature extraction / PCA as for training"
        )


class FitError(ValueError):
    """EM produced a non-finite log-likelihood. ``iteration``: the first such EM iteration (0-based)."""

    def __init__(self, message: str, iteration: int):
        super().__init__(message)
        self.iteration = iteration


class FewDemonstrationsWarning(UserWarning):
    """A model fitted on fewer than two demonstrations."""


def warn_few_demos(num_sequences: int) -> None:
    if num_sequences < 2:
        warnings.warn(
            f"fitting on {num_sequences} demonstration: the model sees one execution and cannot learn what varies "
            "between executions (its likelihoods of new ones are unreliable); fit on two or more",
            FewDemonstrationsWarning,
            stacklevel=3,
        )


def check_fit_trace(model):
    """Raises FitError if the fit's log-likelihood trace (``model.info``) is not finite. Returns model."""
    info = getattr(model, "info", None)
    if info is None:
        return model
    iterations = int(info.iterations)
    trace = np.asarray(info.trace)[:iterations]
    bad = np.flatnonzero(~np.isfinite(trace))
    if bad.size:
        i = int(bad[0])
        raise FitError(
            f"EM failed: the training log-likelihood is {trace[i]} at iteration {i} (of {iterations} run). "
            "Check the data for near-duplicate or constant keyframes; try init='kmeans', fewer states, a larger "
            "min_covar / covariance_prior, a smaller learning_rate (flows), or float64 "
            "(jax.config.update('jax_enable_x64', True))",
            iteration=i,
        )
    return model
