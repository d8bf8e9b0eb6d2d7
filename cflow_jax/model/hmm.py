"""The model pytree and the public scoring functions, the same for every model kind.

A model holds its parameters in log space, the emission parameters of its family (fitted
on standardised data) and the standardisation itself, so that every public function
takes data in the user's own units.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from cflow_jax import inference
from cflow_jax.data.buckets import pad_to_buckets
from cflow_jax.data.demos import Demos, default_float_dtype
from cflow_jax.data.validation import as_demos, as_key, check_feature_dim, check_int
from cflow_jax.emissions import family_of
from cflow_jax.emissions.base import HMMConfig
from cflow_jax.inference import parallel as parallel_inference

Array = jax.Array


@struct.dataclass
class FitInfo:
    """How a fit went.

    iterations: () int32, EM iterations run.
    trace: (max_iters,) mean per-demo forward log-likelihood of the training demos at each
        iteration (in the data's units), NaN after the last iteration.
    converged: () bool, True if the fit stopped on the convergence criterion, False if on the cap.
    capacity: how ``capacity="auto"`` chose the flow's capacity (``results.capacity_selection.CapacitySelection``), or None.
    key: the key ``cj.fit`` was given, as PRNGKey data ((2,) uint32 for an int seed), or None;
        a monitor's cross-fitting refits with it (``cj.fit_monitor``'s default key).
    """

    iterations: Array
    trace: Array
    converged: Array
    capacity: Any = None
    key: Any = None

    def __repr__(self) -> str:
        """Short: the iterations, how EM stopped and the capacity choice; the trace on request (``info.trace``)."""
        try:
            stopped = f"{int(self.iterations)} EM iterations, {'criterion met' if bool(self.converged) else 'iteration cap reached'}"
        except (TypeError, ValueError):  # a stack of fits (sweep members) or traced values
            stopped = f"iterations {getattr(self.iterations, 'shape', '?')}"
        capacity = "" if self.capacity is None else f"; {self.capacity!r}"
        return f"FitInfo({stopped}{capacity})"


@struct.dataclass
class HMM:
    """An HMM of any model kind.

    config: the model kind and its settings (static under jit).
    log_initial: (K,) log p(s_1 = k).
    log_transition: (K, K) log p(s_{t+1} = k | s_t = j) at [j, k].
    log_end: (K,) log end probabilities (the mean over training demos of p(s_T = k | x)).
    emission: the emission family's parameter pytree, on standardised data.
    shift, scale: (D,) standardisation z = (x - shift) / scale fitted on the training data.
    state_mask: (K,) bool; inactive states (sweeps) have -inf initial and incoming log-probabilities.
    info: FitInfo of the fit that produced the model, or None.
    """

    config: HMMConfig = struct.field(pytree_node=False)
    log_initial: Array
    log_transition: Array
    log_end: Array
    emission: Any
    shift: Array
    scale: Array
    state_mask: Array
    info: Any = None

    @property
    def num_states(self) -> int:
        return int(self.log_initial.shape[-1])

    @property
    def num_features(self) -> int:
        return int(self.shift.shape[-1])

    @property
    def initial_probs(self) -> Array:
        return jnp.exp(self.log_initial)

    @property
    def transition_matrix(self) -> Array:
        return jnp.exp(self.log_transition)

    @property
    def end_probs(self) -> Array:
        return jnp.exp(self.log_end)


def standardize(model: HMM, x: Array) -> Array:
    return (x - model.shift) / model.scale


def emission_log_likes(model: HMM, x: Array) -> Array:
    """log p(x_t | s_t = k) in the data's units. Shapes: (..., D) -> (..., K); -inf on inactive states."""
    family = family_of(model.config)
    log_likes = family.log_prob(model.config, model.emission, standardize(model, x))
    log_likes = log_likes - jnp.sum(jnp.log(model.scale))
    return jnp.where(model.state_mask, log_likes, -jnp.inf)


def _batched(fn, model: HMM, demos: Demos, *args):
    log_likes = emission_log_likes(model, demos.x)
    return jax.vmap(fn, in_axes=(None, None, 0, 0) + (0,) * len(args))(
        model.log_initial, model.log_transition, log_likes, demos.lengths, *args
    )


METHODS = {"sequential": inference, "parallel": parallel_inference}


def check_method(method, name: str, supported=tuple(METHODS)) -> str:
    """method if ``name`` supports it, else a ValueError that says what to pass."""
    if method not in supported:
        choices = " or ".join(repr(m) for m in supported)
        why = " (it has no parallel form)" if method == "parallel" else ""
        raise ValueError(f"{name} takes method={choices}{why}; got method={method!r}")
    return method


@functools.partial(jax.jit, static_argnames="method")
def _log_likelihood(model, demos, method="sequential"):
    return _batched(METHODS[method].log_marginal, model, demos)


@functools.partial(jax.jit, static_argnames="method")
def _smoother(model, demos, method="sequential"):
    return _batched(METHODS[method].smoother, model, demos)


@functools.partial(jax.jit, static_argnames="method")
def _forward(model, demos, method="sequential"):
    return _batched(METHODS[method].forward, model, demos)


def terminal_from_forward(model: HMM, fwd: inference.ForwardResult, lengths: Array) -> Array:
    """sum_k p(s_T = k | x) end_k from a batched forward pass. -> (R,)."""
    last = jnp.take_along_axis(fwd.filtered, (lengths - 1)[:, None, None], axis=1)[:, 0]
    return last @ model.end_probs


def log_terminal_from_log_forward(model: HMM, fwd: inference.LogForwardResult, lengths: Array) -> Array:
    """log sum_k p(s_T = k | x) end_k = logsumexp_k(log filtered_T(k) + log end_k) from a
    batched log-space forward pass. -> (R,)."""
    last = jnp.take_along_axis(fwd.log_filtered, (lengths - 1)[:, None, None], axis=1)[:, 0]
    return jax.nn.logsumexp(last + model.log_end, axis=-1)


@jax.jit
def _log_terminal_probability(model, demos):
    return log_terminal_from_log_forward(model, _batched(inference.log_forward, model, demos), demos.lengths)


@functools.partial(jax.jit, static_argnames="method")
def _viterbi(model, demos, method="sequential"):
    return _batched(METHODS[method].viterbi, model, demos)


@jax.jit
def _sample_posterior(model, demos, keys):
    def one(log_initial, log_transition, log_likes, length, key):
        return inference.sample_posterior(key, log_initial, log_transition, log_likes, length)

    return _batched(one, model, demos, keys)


def scoring_model(model: HMM) -> HMM:
    """The model as the scoring programs see it: the config's fitting-only settings
    (``TRAINING_FIELDS``) at their defaults and no FitInfo, so that models which differ only
    in how they were fitted share one compiled program. Scores are unchanged."""
    return model.replace(config=_scoring_config(model.config), info=None)


@functools.lru_cache(maxsize=256)
def _scoring_config(config: HMMConfig) -> HMMConfig:
    return config.canonical(config.TRAINING_FIELDS)


def score_batched(fn, model: HMM, demos, per_step: bool = False, pad_steps: bool = True):
    """fn(scoring_model(model), demos) on the checked demos padded to bucket shapes
    (``data.buckets``; T_max only with pad_steps), cut back to (R,) or, with per_step,
    (R, T_max) leading axes. What every public scoring function runs through."""
    demos = as_demos(demos)
    check_feature_dim(model.num_features, demos)
    r, t = demos.x.shape[:2]
    out = fn(scoring_model(model), pad_to_buckets(demos, steps=pad_steps, dtype=model.shift.dtype))
    if out.shape[0] == r and (not per_step or out.shape[1] == t):
        return out
    return out[:r, :t] if per_step else out[:r]


def log_likelihood(model: HMM, demos, method: str = "sequential") -> Array:
    """Forward log p(x_{1:T}) of each demo. Demos (R, T_max, D) -> (R,).

    method: "sequential" (a scan over time) or "parallel" (an associative scan,
    ``inference.parallel``: log2(T) depth for ~2K times the work; for long sequences on
    an accelerator). Both give the same result up to rounding; so do the other functions
    that take a method."""
    method = check_method(method, "log_likelihood")
    return score_batched(functools.partial(_log_likelihood, method=method), model, demos)


def posteriors(model: HMM, demos, method: str = "sequential") -> Array:
    """Smoothed p(s_t = k | x). -> (R, T_max, K), zero rows past each length. method: as log_likelihood."""
    method = check_method(method, "posteriors")
    # The parallel smoother's backward scan groups steps from the end, so padding T_max would
    # change its rounding: only R is padded there.
    return score_batched(lambda m, d: _smoother(m, d, method=method).smoothed, model, demos, per_step=True, pad_steps=method == "sequential")


def filtered_posteriors(model: HMM, demos, method: str = "sequential") -> Array:
    """Filtered p(s_t = k | x_{1:t}). -> (R, T_max, K); rows past a length repeat the last. method: as log_likelihood."""
    method = check_method(method, "filtered_posteriors")
    return score_batched(lambda m, d: _forward(m, d, method=method).filtered, model, demos, per_step=True)


def terminal_probability(model: HMM, demos, method: str = "sequential") -> Array:
    """sum_k p(s_T = k | x) end_k of each demo. -> (R,).

    The exponential of ``log_terminal_probability``: it underflows to 0 below the dtype's
    smallest number (float32: about e^-103), where the log form stays exact.
    """
    return jnp.exp(log_terminal_probability(model, demos, method))


def log_terminal_probability(model: HMM, demos, method: str = "sequential") -> Array:
    """log sum_k p(s_T = k | x) end_k of each demo, computed in log space. -> (R,).

    -inf only where every state with positive end probability is impossible at T.
    method: "sequential" only (this log-space pass keeps masses far below the dtype's
    smallest number; the parallel filter's probabilities cannot).
    """
    check_method(method, "log_terminal_probability", ("sequential",))
    return score_batched(_log_terminal_probability, model, demos)


def viterbi(model: HMM, demos, method: str = "sequential") -> Array:
    """Most likely state paths. -> (R, T_max) int32, -1 past each length.

    method: as log_likelihood; "parallel" runs the max-plus associative scan and composes
    the back-pointers in a second scan. The paths agree wherever the best path is unique
    beyond rounding."""
    method = check_method(method, "viterbi")
    return score_batched(functools.partial(_viterbi, method=method), model, demos, per_step=True)


def sample_states(model: HMM, demos, key, method: str = "sequential") -> Array:
    """One state path per demo drawn from p(s | x). -> (R, T_max) int32, -1 past each length.

    key: an int seed or a PRNGKey. method: "sequential" only."""
    check_method(method, "sample_states", ("sequential",))
    demos = as_demos(demos)
    keys = jax.random.split(as_key(key), len(demos))

    def draw(m, padded):  # padded sequences get copies of the first key; their paths are dropped
        return _sample_posterior(m, padded, jnp.concatenate([keys, jnp.broadcast_to(keys[:1], (len(padded) - len(keys),) + keys.shape[1:])]))

    return score_batched(draw, model, demos, per_step=True, pad_steps=False)  # its keys split over T_max


def _sample_chain(model: HMM, key, num_sequences: int, length: int) -> Array:
    def one(key):
        keys = jax.random.split(key, length)
        first = jax.random.categorical(keys[0], model.log_initial)

        def step(state, k):
            nxt = jax.random.categorical(k, model.log_transition[state])
            return nxt, nxt

        _, rest = jax.lax.scan(step, first, keys[1:])
        return jnp.concatenate([first[None], rest]).astype(jnp.int32)

    return jax.vmap(one)(jax.random.split(key, num_sequences))


def sample(model: HMM, key, num_sequences: int, length: int) -> tuple[Demos, Array]:
    """Draws sequences from the model. -> (Demos with x (N, length, D), states (N, length) int32).

    key: an int seed or a PRNGKey; num_sequences, length: integers >= 1."""
    num_sequences = check_int(num_sequences, "num_sequences", 1)
    length = check_int(length, "length", 1)
    return _sample(model, as_key(key), num_sequences, length)


_sample_chain_jit = jax.jit(_sample_chain, static_argnums=(2, 3))


@jax.jit
def _sample_core(model, key, states):
    family = family_of(model.config)
    z = family.sample(model.config, model.emission, key, states.reshape(-1))
    return z.reshape(*states.shape, -1) * model.scale + model.shift


def _sample(model, key, num_sequences, length):
    k_states, k_x = jax.random.split(key)
    states = _sample_chain_jit(model, k_states, num_sequences, length)
    x = _sample_core(model, k_x, states)
    demos = Demos(x=x, lengths=jnp.full((num_sequences,), length, jnp.int32))
    return demos, states


def _log_probs(p, name: str, shape) -> Array:
    p = np.asarray(p, dtype=np.float64)
    if p.shape != shape:
        raise ValueError(f"{name} must have shape {shape}; got {p.shape}")
    if np.any(p < 0) or not np.all(np.isfinite(p)):
        raise ValueError(f"{name} must be finite and non-negative")
    if not np.allclose(p.sum(axis=-1), 1.0, atol=1e-6):
        raise ValueError(f"{name} must sum to 1 along its last axis")
    with np.errstate(divide="ignore"):
        return jnp.asarray(np.log(p), default_float_dtype())


def gaussian_hmm(initial_probs, transition_matrix, means, covariances, end_probs=None, covariance_type: str = "full", **config_kwargs) -> HMM:
    """A Gaussian HMM from given parameters (no standardisation).

    Shapes: (K,), (K, K), (K, D), covariances in hmmlearn's shape of ``covariance_type``
    ("full" (K, D, D), "diag" (K, D), "spherical" (K,), "tied" (D, D)), optional (K,)
    end_probs (default uniform). config_kwargs go to GaussianHMMConfig.
    """
    from cflow_jax.emissions.gaussian import GaussianHMMConfig, GaussianParams, full_covariances

    means = np.asarray(means, dtype=np.float64)
    if means.ndim != 2:
        raise ValueError(f"means must have shape (K, D); got {means.shape}")
    k, d = means.shape
    covariances = full_covariances(covariances, covariance_type, k, d)
    try:
        trils = np.linalg.cholesky(0.5 * (covariances + np.swapaxes(covariances, -1, -2)))
    except np.linalg.LinAlgError:
        raise ValueError("covariances must be symmetric positive-definite") from None
    end_probs = np.full(k, 1.0 / k) if end_probs is None else end_probs
    dtype = default_float_dtype()
    return HMM(
        config=GaussianHMMConfig(num_states=k, covariance_type=covariance_type, **config_kwargs),
        log_initial=_log_probs(initial_probs, "initial_probs", (k,)),
        log_transition=_log_probs(transition_matrix, "transition_matrix", (k, k)),
        log_end=_log_probs(end_probs, "end_probs", (k,)),
        emission=GaussianParams(jnp.asarray(means, dtype), jnp.asarray(trils, dtype)),
        shift=jnp.zeros(d, dtype),
        scale=jnp.ones(d, dtype),
        state_mask=jnp.ones(k, bool),
    )
