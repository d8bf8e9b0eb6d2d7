"""Expectation-maximisation for every model kind, as one jitted program per fit.

EM runs inside ``lax.while_loop`` until the convergence criterion of ``HMMConfig`` holds
or ``max_iters`` is reached; its carry (``EMState``) holds everything needed to continue a
fit exactly, so a fit can also run in chunks (``em_continue``). One iteration is
``em.steps.e_step`` + ``em.steps.m_step``; where it starts, ``em.start``.

This module is EM only: it knows no storage and no capacity search. ``cflow_jax.fit``
(``cflow_jax.fitting.training``) chooses capacities and runs checkpointed, resumable fits on top of it.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from cflow_jax._utils.fit_compile import fit_jit
from cflow_jax._utils.memory_maps import release_if_crowded
from cflow_jax._utils.progress import progress_bar, progress_callback
from cflow_jax.data.validation import as_demos, as_key, check_fit_trace, check_num_states, warn_few_demos
from cflow_jax.data.demos import Demos, length_mask
from cflow_jax.em.start import (  # noqa: F401 (re-exported: where EM starts)
    _initial_model_jit,
    _standardized,
    fit_standardizer,
    initial_model,
    kmeans_responsibilities,
    segment_responsibilities,
    standardized,
    starting_model,
)
from cflow_jax.em.steps import FREEZABLE, Statistics, closed_form_probabilities, e_step, m_step  # noqa: F401 (re-exported)
from cflow_jax.emissions.base import HMMConfig
from cflow_jax.emissions import family_of
from cflow_jax.model.hmm import HMM, FitInfo

Array = jax.Array


class StoppingRule(NamedTuple):
    """The convergence settings of ``HMMConfig`` as traced values: () tol (trace dtype), () window, () patience (int32)."""

    tol: Array
    window: Array
    patience: Array


def stopping_rule(config: HMMConfig, dtype) -> StoppingRule:
    """The config's tol, window and patience as arrays (tol in the trace's dtype)."""
    return StoppingRule(jnp.asarray(config.tol, dtype), jnp.asarray(config.window, jnp.int32), jnp.asarray(config.patience, jnp.int32))


def stopping_program(config: HMMConfig, dtype) -> tuple[HMMConfig, StoppingRule]:
    """(the config an EM program is compiled for, the rule it is passed): the config with its
    stopping fields at their defaults, and those fields as traced values, so that fits that
    differ only in tol, window or patience share one program."""
    return config.canonical(config.STOPPING_FIELDS), stopping_rule(config, dtype)


def _criterion(trace: Array, i: Array, rule: StoppingRule) -> Array:
    """Whether iteration i is below tolerance: |moving-average change| < tol."""
    w = rule.window
    prev = trace[jnp.maximum(i - w, 0)]
    change = (trace[i] - prev) / w.astype(trace.dtype)
    return (i >= w) & (jnp.abs(change) < rule.tol)


class EMState(NamedTuple):
    """The full carry of the EM loop: everything needed to continue a fit exactly.

    iteration: () int32, EM iterations done so far.
    model: the current model (after ``iteration`` M-steps).
    opt_state: the emission family's optimizer state.
    trace: (max_iters,) mean per-demo training log-likelihood per iteration, NaN after the last.
    streak: () int32, consecutive iterations below tolerance.
    key: PRNGKey for the remaining M-steps.
    """

    iteration: Array
    model: HMM
    opt_state: object
    trace: Array
    streak: Array
    key: Array


def em_init(model: HMM, z: Array, key) -> EMState:
    """The EM carry before the first iteration. Pure and jittable."""
    config = model.config
    family = family_of(config)
    trace0 = jnp.full((config.max_iters,), jnp.nan, z.dtype)
    opt_state0 = family.init_optimizer(config, model.emission)
    return EMState(jnp.array(0, jnp.int32), model.replace(info=None), opt_state0, trace0, jnp.array(0, jnp.int32), key)


def em_done(state: EMState, config: HMMConfig, rule: StoppingRule | None = None) -> Array:
    """() bool: the fit has stopped (criterion held ``patience`` times, or the cap).
    rule: the stopping settings as traced values (default: the config's, as constants)."""
    patience = config.patience if rule is None else rule.patience
    return (state.iteration >= config.max_iters) | (state.streak >= patience)


def em_continue(
    state: EMState,
    z: Array,
    lengths: Array,
    stop_at=None,
    freeze: tuple = (),
    progress: bool = False,
    seq_weights: Array | None = None,
    rule: StoppingRule | None = None,
) -> EMState:
    """Runs EM iterations from ``state`` until it is done or ``stop_at`` iterations are reached.

    stop_at: () int (may be traced), default max_iters. Running in chunks
    (``em_continue(em_continue(s, stop_at=n), stop_at=m)``) gives exactly the iterations
    of one call: the loop body sees nothing but the carry. Pure and jittable (freeze,
    progress static); under vmap each member stops on its own (finished members are frozen).
    seq_weights: optional (R,) sequence weights (see ``e_step``). rule: the stopping
    settings as traced values (default: the config's; see ``run_em_program``).
    """
    config = state.model.config
    rule = stopping_rule(config, state.trace.dtype) if rule is None else rule
    stop_at = config.max_iters if stop_at is None else jnp.minimum(stop_at, config.max_iters)
    if seq_weights is None:
        mean_length = jnp.mean(lengths)
    else:
        mean_length = jnp.sum(seq_weights * lengths) / jnp.maximum(jnp.sum(seq_weights), 1e-12)
    log_scale_per_demo = mean_length * jnp.sum(jnp.log(state.model.scale))

    def cond(carry):
        return (carry.iteration < stop_at) & ~em_done(carry, config, rule)

    def body(carry):
        i, model, opt_state, trace, streak, key = carry
        key, k_m = jax.random.split(key)
        stats = e_step(model, z, lengths, seq_weights)
        trace = trace.at[i].set(stats.mean_log_likelihood - log_scale_per_demo)
        streak = jnp.where(_criterion(trace, i, rule), streak + 1, 0)
        model, opt_state = m_step(model, opt_state, stats, z, lengths, k_m, freeze, seq_weights)
        if progress:
            progress_callback(i, trace[i])
        return EMState(i + 1, model, opt_state, trace, streak, key)

    return lax.while_loop(cond, body, state)


def em_result(state: EMState, rule: StoppingRule | None = None) -> HMM:
    """The model of an EM carry, with its FitInfo."""
    patience = state.model.config.patience if rule is None else rule.patience
    return state.model.replace(info=FitInfo(state.iteration, state.trace, state.streak >= patience))


def run_em(model: HMM, z: Array, lengths: Array, key, freeze: tuple = (), progress: bool = False, rule: StoppingRule | None = None) -> HMM:
    """EM from a starting model on standardised data. Pure and jittable (freeze, progress static)."""
    return em_result(em_continue(em_init(model, z, key), z, lengths, freeze=freeze, progress=progress, rule=rule), rule)


_run_em_jit = fit_jit(run_em, static_argnames=("freeze", "progress"))


def run_em_program(model: HMM, z: Array, lengths: Array, key, freeze: tuple = (), progress: bool = False) -> HMM:
    """``run_em`` compiled once for every stopping rule: tol, window and patience are passed
    as traced values and the program's config holds their defaults, so fits that differ only
    there share one program (the result carries the model's own config)."""
    config = model.config
    program_config, rule = stopping_program(config, z.dtype)
    fitted = _run_em_jit(model.replace(config=program_config), z, lengths, key, freeze=freeze, progress=progress, rule=rule)
    return fitted.replace(config=config)


def start_and_run_em(config: HMMConfig, key, x: Array, lengths: Array, shift: Array, scale: Array,
                     freeze: tuple = (), progress: bool = False, rule: StoppingRule | None = None) -> HMM:
    """``starting_model`` (no init_model) and ``run_em`` in one program: raw (R, T, D) x and
    the standardiser's (D,) shift and scale -> the fitted model. Key use as ``fit_checked``'s."""
    z = standardized(x, shift, scale, length_mask(lengths, x.shape[1]))
    k_init, k_em = jax.random.split(key)
    model = initial_model(config, k_init, z, lengths, shift, scale)
    return run_em(model, z, lengths, k_em, freeze=freeze, progress=progress, rule=rule)


# One program from the raw data to the fitted model: one trace and one compilation (or one
# persistent-cache load) instead of a start program, an EM program and the small ops between.
_start_and_run_jit = fit_jit(start_and_run_em, static_argnames=("config", "freeze", "progress"))


def start_and_run_program(config: HMMConfig, demos: Demos, key, freeze: tuple = (), progress: bool = False) -> HMM:
    """``start_and_run_em`` compiled once for every stopping rule (as ``run_em_program``)."""
    shift, scale = fit_standardizer(demos)
    program_config, rule = stopping_program(config, demos.x.dtype)
    fitted = _start_and_run_jit(program_config, key, demos.x, demos.lengths, shift, scale, freeze=freeze, progress=progress, rule=rule)
    return fitted.replace(config=config)


_em_init_jit = fit_jit(em_init)
_em_continue_jit = jax.jit(em_continue, static_argnames=("freeze", "progress"))


def continue_em_program(state: EMState, z: Array, lengths: Array, stop_at, freeze: tuple = (), progress: bool = False) -> EMState:
    """``em_continue`` up to iteration ``stop_at``, compiled once for every stopping rule (as
    ``run_em_program``: the program's config holds the defaults, the state keeps its own)."""
    config = state.model.config
    program_config, rule = stopping_program(config, z.dtype)
    program_state = state._replace(model=state.model.replace(config=program_config))
    state = _em_continue_jit(program_state, z, lengths, stop_at, freeze=freeze, progress=progress, rule=rule)
    return state._replace(model=state.model.replace(config=config))


def validate_freeze(freeze) -> tuple:
    """freeze as a sorted tuple of names among FREEZABLE, or a ValueError."""
    freeze = tuple(sorted(set(freeze)))
    bad = [f for f in freeze if f not in FREEZABLE]
    if bad:
        raise ValueError(f"freeze may only name {FREEZABLE}; got {bad}")
    return freeze


def fit_checked(config: HMMConfig, demos: Demos, key, init_model: HMM | None = None, freeze: tuple = (), progress: bool = False) -> HMM:
    """EM on data already checked: demos a Demos, key a PRNGKey, freeze from ``validate_freeze``,
    config not choosing its capacity. One compiled program; the trace is checked (``FitError``)."""
    with progress_bar(config.max_iters, enabled=progress, desc=type(config).__name__):
        if init_model is None:
            fitted = start_and_run_program(config, demos, key, freeze=freeze, progress=progress)
        else:
            model, z = starting_model(config, demos, key, init_model)
            fitted = run_em_program(model, z, demos.lengths, jax.random.split(key)[1], freeze=freeze, progress=progress)
    return check_fit_trace(fitted)


def fit(config: HMMConfig, demos, key=None, *, init_model: HMM | None = None, freeze=(), progress: bool = False) -> HMM:
    """EM alone: ``cflow_jax.fit`` without capacity search or checkpoints (same arguments, same result).

    demos: Demos, a list of (T_i, D) arrays or one (T, D) array; key: an int seed or a PRNGKey.
    A flow config with capacity="auto" needs ``init_model`` here (whose capacity is then
    kept); choosing a capacity from the data is ``cflow_jax.fit``'s job.
    """
    if not isinstance(config, HMMConfig):
        raise ValueError(f"config must be a model config such as GaussianHMMConfig; got {type(config).__name__}")
    demos = as_demos(demos)
    check_num_states(config.num_states, demos)
    freeze = validate_freeze(freeze)
    release_if_crowded()
    key = as_key(key)
    if init_model is None:
        warn_few_demos(len(demos))
    if config.chooses_capacity:
        if init_model is None:
            raise ValueError("capacity='auto' is chosen on held-out demos by cflow_jax.fit; em.fit runs EM only (pass capacity='fixed')")
        config = config.replace(capacity="fixed")
    return fit_checked(config, demos, key, init_model, freeze, progress)
