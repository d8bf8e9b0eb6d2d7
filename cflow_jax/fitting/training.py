"""``cflow_jax.fit``: the training driver above EM, the capacity search and checkpoints.

EM itself (``em/loop.py``) knows no storage and no capacity search. This module puts the three
together behind the one public entry point: a flow config with capacity="auto" first
chooses its capacity (``fitting.capacity.fit_auto_capacity``); with a ``checkpoint_path`` EM runs
in chunks (``em.em_continue``, which gives exactly the iterations of one call) and the
full EM state is saved after each chunk (``storage.io.save_fit_state``), so that a
killed fit resumes where it stopped.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from cflow_jax import em
from cflow_jax._utils.memory_maps import release_if_crowded
from cflow_jax._utils.progress import progress_bar
from cflow_jax.data.demos import Demos
from cflow_jax.data.validation import (
    as_demos,
    as_key,
    check_fit_trace,
    check_num_states,
    demo_groups,
    is_integer,
    key_data,
    warn_few_demos,
    warn_states_beyond_keyframes,
)
from cflow_jax.emissions.base import HMMConfig
from cflow_jax.fitting.capacity import fit_auto_capacity
from cflow_jax.results.capacity_selection import data_fingerprint
from cflow_jax.model.hmm import HMM
from cflow_jax.storage import io as checkpoint_io

__all__ = ["fit", "data_fingerprint", "fold_fitter"]


def fit(
    config: HMMConfig,
    demos,
    key=None,
    *,
    init_model: HMM | None = None,
    freeze=(),
    progress: bool = False,
    checkpoint_path=None,
    checkpoint_every: int | None = None,
    resume: bool = False,
    groups=None,
) -> HMM:
    """Fits a model of the kind ``config`` names to demos by EM.

    demos: Demos, a list of (T_i, D) arrays or one (T, D) array. key: an int seed or a
        PRNGKey (initialisation, noise; default 0).
    init_model: continue EM from this model (its standardisation is kept) instead of
        initialising from the data; its config must have the same number of states.
    freeze: names among "initial", "transition", "end", "emission" kept fixed.
    progress: show a progress bar of EM iterations (with ``capacity="auto"``: of the capacity
        search's levels, each with its held-out score; the chosen level is not fitted again).
    checkpoint_path: a directory; with ``checkpoint_every=N`` EM runs in chunks of N
        iterations and the full EM state (iteration, model, optimizer state, trace,
        streak, key) is saved there (atomically, replacing the previous one) after each
        chunk. Chunking does not change the result.
    resume: continue from the EM state saved at ``checkpoint_path`` if there is one (it must
        come from the same config and data; ``key``/``init_model`` are then not used) and
        otherwise start afresh. A finished checkpoint returns its model at once.
    groups: (R,) demonstration id of every sequence (default ``demos.ids``, which every
        loader and ``cj.datasets.lasa_keyframes`` set; without ids every sequence is its own
        demonstration). Accepted for every model kind: a flow with ``capacity="auto"`` holds
        out whole demonstrations when it chooses its capacity; the kinds without a held-out
        step (Gaussian HMM, GenHMM, capacity="fixed") do not use it.
    Returns the fitted HMM; ``model.info`` holds iterations, the log-likelihood trace,
    whether the criterion (not the cap) stopped it and the key (``FitInfo.key``, which a
    monitor's refits reuse). Raises ``FitError`` (a ValueError) naming
    the iteration when the training log-likelihood became NaN or infinite. A fit from scratch
    on fewer than two demonstrations warns (``FewDemonstrationsWarning``), and so does one
    with more states than the longest sequence has keyframes
    (``MoreStatesThanKeyframesWarning``). With
    ``capacity="auto"`` the model's config is the chosen level (capacity="fixed") and
    ``model.info.capacity`` tells how it was chosen (``cflow_jax.fitting.capacity``); with
    ``init_model`` the capacity it carries is kept.
    """
    if not isinstance(config, HMMConfig):
        raise ValueError(f"config must be a model config such as GaussianHMMConfig; got {type(config).__name__}")
    if checkpoint_path is None and (checkpoint_every is not None or resume):
        raise ValueError("checkpoint_every and resume need a checkpoint_path")
    if checkpoint_every is not None and (not is_integer(checkpoint_every) or checkpoint_every < 1):
        raise ValueError(f"checkpoint_every must be an integer >= 1; got {checkpoint_every!r}")
    demos = as_demos(demos)
    check_num_states(config.num_states, demos)
    groups = demo_groups(groups, demos)
    freeze = em.validate_freeze(freeze)
    release_if_crowded()
    key = as_key(key)
    if init_model is None:
        warn_few_demos(len(demos))
        warn_states_beyond_keyframes(config.num_states, demos)
    selection = None
    if config.chooses_capacity:
        if init_model is not None:
            config = config.replace(capacity="fixed")
        else:
            chosen = fit_auto_capacity(config, demos, key, groups=groups, progress=progress)
            if checkpoint_path is None and not freeze:
                return _with_key(check_fit_trace(chosen), key)
            config, selection = chosen.config, chosen.info.capacity
    fit_key = key_data(key)
    if checkpoint_path is None:
        fitted = em.fit_checked(config, demos, key, init_model, freeze, progress)
    else:
        fitted, fit_key = _checkpointed_fit(config, demos, key, init_model, freeze, progress, checkpoint_path, checkpoint_every, resume)
    return _with_key(fitted if selection is None else fitted.replace(info=fitted.info.replace(capacity=selection)), fit_key)


def _with_key(model: HMM, key) -> HMM:
    """The model with the fit's key in its FitInfo, as raw PRNGKey data."""
    return model.replace(info=model.info.replace(key=key_data(key)))


def fold_fitter(model: HMM, config: HMMConfig, key):
    """(fold, training demos) -> ``fit(config, train, key)`` for cross-fitting ``model``, or None
    when the model carries no fold fits: where its capacity search fitted this config on exactly
    these demos with this key (``model.info.capacity.fold_fits``), that model is returned
    instead of being fitted again (the same fit, to float rounding)."""
    selection = getattr(model.info, "capacity", None)
    fold_fits = getattr(selection, "fold_fits", None)
    if fold_fits is None:
        return None

    def fit_fold(fold, train):
        shared = fold_fits.lookup(config, train, key)
        return fit(config, train, key) if shared is None else shared

    return fit_fold


def _checkpointed_fit(config: HMMConfig, demos: Demos, key, init_model, freeze: tuple, progress: bool, path, every, resume: bool):
    """EM in chunks of ``every`` iterations, the EM state saved at ``path`` after each chunk.

    Returns (the fitted model, the key data the fit started from: a resumed fit's saved one)."""
    fingerprint = data_fingerprint(demos, freeze)
    state = checkpoint_io.load_fit_state(path, config, fingerprint) if resume and checkpoint_io.exists(path) else None
    fit_key = key_data(key)
    if state is None:
        model, z = em.starting_model(config, demos, key, init_model)
        state = em._em_init_jit(model, z, jax.random.split(key)[1])
    else:
        saved = checkpoint_io.saved_fit_key(path)
        fit_key = fit_key if saved is None else saved
        model = state.model
        z = em._standardized(jnp.asarray(demos.x, model.shift.dtype), model.shift, model.scale, demos.mask)
    every = int(every or config.max_iters)
    with progress_bar(config.max_iters, enabled=progress, desc=type(config).__name__) as bar:
        if bar is not None:
            bar.update(int(state.iteration))
        while not bool(em.em_done(state, config)):
            stop_at = jnp.asarray(min(int(state.iteration) + every, config.max_iters), jnp.int32)
            state = em.continue_em_program(state, z, demos.lengths, stop_at, freeze=freeze, progress=progress)
            checkpoint_io.save_fit_state(state, path, fingerprint, fit_key)
    return check_fit_trace(em.em_result(state)), fit_key
