"""Expectation-maximisation for every model kind, as one jitted program per fit.

The E-step runs forward-backward on the emission log-likelihoods (its posteriors are
constants to the M-step); the M-step updates initial, transition and end probabilities
in closed form (with a Dirichlet pseudo-count) and hands the posteriors to the emission
family's own ``m_step``. EM runs inside ``lax.while_loop`` until the convergence
criterion of ``HMMConfig`` holds or ``max_iters`` is reached.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from cflow_jax import inference
from cflow_jax._memory_maps import release_if_crowded
from cflow_jax._progress import progress_callback, progress_bar
from cflow_jax._validation import as_demos, as_key, check_feature_dim, check_fit_trace, check_num_states, is_integer, warn_few_demos
from cflow_jax.data.demos import Demos
from cflow_jax.emissions import family_of
from cflow_jax.emissions.base import HMMConfig
from cflow_jax.hmm import HMM, FitInfo

Array = jax.Array

FREEZABLE = ("initial", "transition", "end", "emission")


class Statistics(NamedTuple):
    """Expected sufficient statistics of a batch.

    mean_log_likelihood: () mean per-demo log p(x) (standardised units).
    smoothed: (R, T, K) p(s_t | x), zero on padding.
    transition_counts: (K, K) summed over demos and time.
    """

    mean_log_likelihood: Array
    smoothed: Array
    transition_counts: Array


def fit_standardizer(demos: Demos) -> tuple[Array, Array]:
    """Mean and scale of the valid keyframes, (D,) each; constant features get scale 1."""
    x = np.asarray(demos.x, np.float64)
    valid = np.asarray(demos.mask)
    points = x[valid]
    mean = points.mean(axis=0)
    std = points.std(axis=0)
    std = np.where(std > 1e-8 * (1.0 + np.abs(mean)), std, 1.0)
    dtype = demos.x.dtype
    return jnp.asarray(mean, dtype), jnp.asarray(std, dtype)


def segment_responsibilities(lengths: Array, num_states: int, max_length: int, num_active=None) -> Array:
    """Left-to-right split: step t of a length-L sequence goes to state round(t (K-1) / (L-1)).

    Shapes: (R,) -> (R, T_max, num_states) one-hot, zero on padding. K = num_active (may be
    traced; default num_states) uses the first K states. (floor(tK/L) would leave the last
    states empty when L < K, the usual case for 5-8 keyframes and K up to 9.)
    """
    num_active = num_states if num_active is None else num_active
    t = jnp.arange(max_length)[None, :]
    denom = jnp.maximum(lengths[:, None] - 1, 1)
    state = jnp.round(t * (num_active - 1) / denom).astype(jnp.int32)
    state = jnp.clip(state, 0, num_active - 1)
    onehot = jax.nn.one_hot(state, num_states)
    return jnp.where((t < lengths[:, None])[:, :, None], onehot, 0.0)


def kmeans_responsibilities(key, x: Array, mask: Array, num_states: int, state_mask=None, iters: int = 20) -> Array:
    """Hard k-means (k-means++ seeding) on the valid keyframes. (R, T, D), (R, T) -> (R, T, K).

    Only centres where state_mask (K,) is True are used.
    """
    points = x.reshape(-1, x.shape[-1])
    valid = mask.reshape(-1)
    state_mask = jnp.ones(num_states, bool) if state_mask is None else state_mask
    inactive = jnp.where(state_mask, 0.0, jnp.inf)[None]
    keys = jax.random.split(key, num_states)

    def add_center(centers, i):
        d2 = jnp.min(jnp.sum((points[:, None] - centers[None]) ** 2, -1) + jnp.where(jnp.arange(num_states) < i, 0.0, jnp.inf)[None], axis=1)
        d2 = jnp.where(jnp.isfinite(d2), d2, 1.0)
        logits = jnp.where(valid, jnp.log(d2 + 1e-12), -jnp.inf)
        choice = jax.random.categorical(keys[i], logits)
        return centers.at[i].set(points[choice]), None

    centers0 = jnp.zeros((num_states, points.shape[1]), points.dtype)
    centers, _ = lax.scan(add_center, centers0, jnp.arange(num_states))

    def lloyd(centers, _):
        assign = jnp.argmin(jnp.sum((points[:, None] - centers[None]) ** 2, -1) + inactive, axis=1)
        w = jax.nn.one_hot(assign, num_states) * valid[:, None]
        counts = w.sum(0)
        new = (w.T @ points) / jnp.maximum(counts, 1.0)[:, None]
        return jnp.where(counts[:, None] > 0, new, centers), None

    centers, _ = lax.scan(lloyd, centers, None, length=iters)
    assign = jnp.argmin(jnp.sum((points[:, None] - centers[None]) ** 2, -1) + inactive, axis=1)
    w = jax.nn.one_hot(assign, num_states) * valid[:, None]
    return w.reshape(*mask.shape, num_states)


def e_step(model: HMM, z: Array, lengths: Array, seq_weights: Array | None = None) -> Statistics:
    """Posteriors of standardised data z (R, T, D).

    seq_weights: optional (R,) weight of each sequence in the statistics (0 leaves a
    sequence out, as if it were not in the batch: how folds share one padded batch)."""
    family = family_of(model.config)
    log_likes = family.log_prob(model.config, model.emission, z)
    log_likes = jnp.where(model.state_mask, log_likes, -jnp.inf)
    posts = jax.vmap(inference.smoother, in_axes=(None, None, 0, 0))(model.log_initial, model.log_transition, log_likes, lengths)
    if seq_weights is None:
        return Statistics(jnp.mean(posts.log_marginal), posts.smoothed, jnp.sum(posts.transition_counts, axis=0))
    w = seq_weights.astype(z.dtype)
    mean_ll = jnp.sum(jnp.where(w > 0, w * posts.log_marginal, 0.0)) / jnp.maximum(jnp.sum(w), 1e-12)
    return Statistics(mean_ll, posts.smoothed * w[:, None, None], jnp.einsum("r,rjk->jk", w, posts.transition_counts))


def _normalized_log(counts: Array, allowed: Array) -> Array:
    """log of counts normalised along the last axis, -inf where not allowed."""
    counts = jnp.where(allowed, counts, 0.0)
    total = jnp.sum(counts, axis=-1, keepdims=True)
    probs = counts / jnp.where(total > 0, total, 1.0)
    return inference._safe_log(probs)


def closed_form_probabilities(config: HMMConfig, stats: Statistics, lengths: Array, state_mask: Array):
    """Initial, transition and end log-probabilities from expected counts (+ pseudo-count)."""
    c = config.pseudo_count
    first = stats.smoothed[:, 0].sum(0)
    last = jnp.take_along_axis(stats.smoothed, (lengths - 1)[:, None, None], axis=1)[:, 0].sum(0)
    pair_mask = state_mask[:, None] & state_mask[None, :]
    log_initial = _normalized_log(first + c, state_mask)
    log_end = _normalized_log(last + c, state_mask)
    log_transition = _normalized_log(stats.transition_counts + c, pair_mask)
    # Rows of inactive states are never used; give them a valid distribution over active states.
    uniform = _normalized_log(jnp.ones_like(stats.transition_counts), pair_mask | ~state_mask[:, None] & state_mask[None, :])
    log_transition = jnp.where(state_mask[:, None], log_transition, uniform)
    return log_initial, log_transition, log_end


def m_step(model: HMM, opt_state, stats: Statistics, z: Array, lengths: Array, key, freeze: tuple = ()):
    """One M-step. Returns (model, opt_state)."""
    family = family_of(model.config)
    log_initial, log_transition, log_end = closed_form_probabilities(model.config, stats, lengths, model.state_mask)
    points = z.reshape(-1, z.shape[-1])
    weights = lax.stop_gradient(stats.smoothed.reshape(-1, stats.smoothed.shape[-1]))
    emission, opt_state_new = family.m_step(model.config, model.emission, opt_state, points, weights, key)
    keep = lambda name, new, old: old if name in freeze else new
    model = model.replace(
        log_initial=keep("initial", log_initial, model.log_initial),
        log_transition=keep("transition", log_transition, model.log_transition),
        log_end=keep("end", log_end, model.log_end),
        emission=keep("emission", emission, model.emission),
    )
    return model, keep("emission", opt_state_new, opt_state)


def initial_model(
    config: HMMConfig, key, z: Array, lengths: Array, shift: Array, scale: Array, state_mask: Array | None = None, seq_weights: Array | None = None
) -> HMM:
    """A starting model: initial responsibilities (segments or k-means) and one closed-form M-step.

    seq_weights: optional (R,) sequence weights (see ``e_step``)."""
    family = family_of(config)
    k = config.num_states
    state_mask = jnp.ones(k, bool) if state_mask is None else state_mask
    mask = jnp.arange(z.shape[1])[None, :] < lengths[:, None]
    if seq_weights is not None:
        mask = mask & (seq_weights[:, None] > 0)
    k_init, k_emission = jax.random.split(key)
    if config.init == "kmeans":
        resp = kmeans_responsibilities(k_init, z, mask, k, state_mask)
    else:
        # Active states come first (sweeps pad with inactive states at the end).
        resp = segment_responsibilities(lengths, k, z.shape[1], jnp.sum(state_mask))
    resp = resp.astype(z.dtype) * state_mask
    if seq_weights is not None:
        resp = resp * seq_weights.astype(z.dtype)[:, None, None]
    stats = Statistics(jnp.zeros((), z.dtype), resp, jnp.einsum("rtj,rtk->jk", resp[:, :-1], resp[:, 1:]))
    log_initial, log_transition, log_end = closed_form_probabilities(config, stats, lengths, state_mask)
    emission = family.init_params(config, k_emission, z.reshape(-1, z.shape[-1]), resp.reshape(-1, k))
    return HMM(config, log_initial, log_transition, log_end, emission, shift, scale, state_mask)


def _criterion(trace: Array, i: Array, config: HMMConfig) -> Array:
    """Whether iteration i is below tolerance: |moving-average change| < tol."""
    w = config.window
    prev = trace[jnp.maximum(i - w, 0)]
    change = (trace[i] - prev) / w
    return (i >= w) & (jnp.abs(change) < config.tol)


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


def em_done(state: EMState, config: HMMConfig) -> Array:
    """() bool: the fit has stopped (criterion held ``patience`` times, or the cap)."""
    return (state.iteration >= config.max_iters) | (state.streak >= config.patience)


def em_continue(
    state: EMState, z: Array, lengths: Array, stop_at=None, freeze: tuple = (), progress: bool = False, seq_weights: Array | None = None
) -> EMState:
    """Runs EM iterations from ``state`` until it is done or ``stop_at`` iterations are reached.

    stop_at: () int (may be traced), default max_iters. Running in chunks
    (``em_continue(em_continue(s, stop_at=n), stop_at=m)``) gives exactly the iterations
    of one call: the loop body sees nothing but the carry. Pure and jittable (freeze,
    progress static); under vmap each member stops on its own (finished members are frozen).
    seq_weights: optional (R,) sequence weights (see ``e_step``).
    """
    config = state.model.config
    stop_at = config.max_iters if stop_at is None else jnp.minimum(stop_at, config.max_iters)
    if seq_weights is None:
        mean_length = jnp.mean(lengths)
    else:
        mean_length = jnp.sum(seq_weights * lengths) / jnp.maximum(jnp.sum(seq_weights), 1e-12)
    log_scale_per_demo = mean_length * jnp.sum(jnp.log(state.model.scale))

    def cond(carry):
        return (carry.iteration < stop_at) & ~em_done(carry, config)

    def body(carry):
        i, model, opt_state, trace, streak, key = carry
        key, k_m = jax.random.split(key)
        stats = e_step(model, z, lengths, seq_weights)
        trace = trace.at[i].set(stats.mean_log_likelihood - log_scale_per_demo)
        streak = jnp.where(_criterion(trace, i, config), streak + 1, 0)
        model, opt_state = m_step(model, opt_state, stats, z, lengths, k_m, freeze)
        if progress:
            progress_callback(i, trace[i])
        return EMState(i + 1, model, opt_state, trace, streak, key)

    return lax.while_loop(cond, body, state)


def em_result(state: EMState) -> HMM:
    """The model of an EM carry, with its FitInfo."""
    config = state.model.config
    return state.model.replace(info=FitInfo(state.iteration, state.trace, state.streak >= config.patience))


def run_em(model: HMM, z: Array, lengths: Array, key, freeze: tuple = (), progress: bool = False) -> HMM:
    """EM from a starting model on standardised data. Pure and jittable (freeze, progress static)."""
    return em_result(em_continue(em_init(model, z, key), z, lengths, freeze=freeze, progress=progress))


_run_em_jit = jax.jit(run_em, static_argnames=("freeze", "progress"))
_em_init_jit = jax.jit(em_init)
_em_continue_jit = jax.jit(em_continue, static_argnames=("freeze", "progress"))


@jax.jit
def _standardized(x, shift, scale, mask):
    return jnp.where(mask[..., None], (x - shift) / scale, 0.0)


def _validate_freeze(freeze) -> tuple:
    freeze = tuple(sorted(set(freeze)))
    bad = [f for f in freeze if f not in FREEZABLE]
    if bad:
        raise ValueError(f"freeze may only name {FREEZABLE}; got {bad}")
    return freeze


def data_fingerprint(demos: Demos, *extra) -> str:
    """A hash of the valid keyframes, the lengths and ``extra`` (to refuse resuming on other data)."""
    import hashlib

    x = np.asarray(demos.x, np.float64)[np.asarray(demos.mask)]
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(np.asarray(demos.lengths, np.int64)).tobytes())
    h.update(np.ascontiguousarray(x).tobytes())
    h.update(repr(extra).encode())
    return h.hexdigest()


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
    progress: show a progress bar of EM iterations.
    checkpoint_path: a directory; with ``checkpoint_every=N`` EM runs in chunks of N
        iterations and the full EM state (iteration, model, optimizer state, trace,
        streak, key) is saved there (atomically, replacing the previous one) after each
        chunk. Chunking does not change the result.
    resume: continue from the EM state saved at ``checkpoint_path`` if there is one (it must
        come from the same config and data; ``key``/``init_model`` are then not used) and
        otherwise start afresh. A finished checkpoint returns its model at once.
    groups: (R,) demonstration id of every sequence, used by ``capacity="auto"`` (flow
        configs) to hold out whole demonstrations; default: every sequence its own demo.
    Returns the fitted HMM; ``model.info`` holds iterations, the log-likelihood trace and
    whether the criterion (not the cap) stopped it. Raises ``FitError`` (a ValueError) naming
    the iteration when the training log-likelihood became NaN or infinite. A fit from scratch
    on fewer than two demonstrations warns (``FewDemonstrationsWarning``). With
    ``capacity="auto"`` the model's config is the chosen level (capacity="fixed") and
    ``model.info.capacity`` tells how it was chosen (``cflow_jax.capacity``); with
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
    freeze = _validate_freeze(freeze)
    release_if_crowded()
    key = as_key(key)
    if init_model is None:
        warn_few_demos(len(demos))
    selection = None
    if config.chooses_capacity:
        if init_model is not None:
            config = config.replace(capacity="fixed")
        else:
            # The capacity search sits a layer above EM; imported here so that fit stays the one entry point.
            from cflow_jax.capacity import fit_auto_capacity

            chosen = fit_auto_capacity(config, demos, key, groups=groups)
            if checkpoint_path is None and not freeze and not progress:
                return check_fit_trace(chosen)
            config, selection = chosen.config, chosen.info.capacity
    elif groups is not None:
        raise ValueError("groups is used only by capacity='auto' flow configs")
    if checkpoint_path is None:
        model, z = _starting_model(config, demos, key, init_model)
        with progress_bar(config.max_iters, enabled=progress, desc=type(config).__name__):
            fitted = _run_em_jit(model, z, demos.lengths, jax.random.split(key)[1], freeze=freeze, progress=progress)
        fitted = check_fit_trace(fitted)
        return fitted if selection is None else fitted.replace(info=fitted.info.replace(capacity=selection))

    from cflow_jax import checkpoint

    fingerprint = data_fingerprint(demos, freeze)
    state = checkpoint.load_fit_state(checkpoint_path, config, fingerprint) if resume and checkpoint.exists(checkpoint_path) else None
    if state is None:
        model, z = _starting_model(config, demos, key, init_model)
        state = _em_init_jit(model, z, jax.random.split(key)[1])
    else:
        model = state.model
        z = _standardized(jnp.asarray(demos.x, model.shift.dtype), model.shift, model.scale, demos.mask)
    every = int(checkpoint_every or config.max_iters)
    with progress_bar(config.max_iters, enabled=progress, desc=type(config).__name__) as bar:
        if bar is not None:
            bar.update(int(state.iteration))
        while not bool(em_done(state, config)):
            stop_at = jnp.asarray(min(int(state.iteration) + every, config.max_iters), jnp.int32)
            state = _em_continue_jit(state, z, demos.lengths, stop_at, freeze=freeze, progress=progress)
            checkpoint.save_fit_state(state, checkpoint_path, fingerprint)
    fitted = check_fit_trace(em_result(state))
    return fitted if selection is None else fitted.replace(info=fitted.info.replace(capacity=selection))


# One compiled program instead of op-by-op dispatch: about 1 s less of a cold fit.
_initial_model_jit = jax.jit(initial_model, static_argnums=0)


def _starting_model(config: HMMConfig, demos: Demos, key, init_model: HMM | None):
    """The model EM starts from and the standardised data. key: the fit's key (its first half initialises)."""
    k_init = jax.random.split(key)[0]
    if init_model is None:
        shift, scale = fit_standardizer(demos)
        z = _standardized(demos.x, shift, scale, demos.mask)
        return _initial_model_jit(config, k_init, z, demos.lengths, shift, scale), z
    check_feature_dim(init_model.num_features, demos)
    if init_model.num_states != config.num_states:
        raise ValueError(f"init_model has {init_model.num_states} states but config asks for {config.num_states}")
    model = init_model.replace(config=config, info=None)
    z = _standardized(jnp.asarray(demos.x, model.shift.dtype), model.shift, model.scale, demos.mask)
    return model, z
