"""Choosing a flow's capacity on held-out demonstrations (``capacity="auto"``).

A C-FlowHMM's flexibility is four traced numbers (``emissions.flow_capacity``: the coupling
gate, input noise, scale bound and weight decay). ``CFlowHMMConfig.capacity_levels`` is a
path of such levels, from the Gaussian HMM (gate 0: couplings held at the identity, the
affine layer fitted in closed form) to a sharp flow. Which one suits a data set depends on
how much data there is, so it is chosen from the data:

1. the demonstrations (``groups``: one id per sequence; without ids every sequence is its
   own demonstration) are dealt round robin into F = min(#demos, capacity_folds) folds;
2. for every level and every fold a model is fitted on the other folds, and every level is
   also fitted on all demos; these (F + 1) x L members are ONE compiled program (``vmap``
   over members; a fold leaves sequences out by giving them weight 0 in EM, so all members
   share the padded batch, the standardisation fitted on all demos and the key);
3. a level's score is the held-out log-likelihood per keyframe, summed over every held-out
   sequence of every fold; the best level wins (ties: the earlier, lower-capacity level);
4. the model returned is the all-demos member of that level. It equals
   ``cj.fit(config.replace(capacity="fixed", **chosen level), demos, key)`` and its config
   says so (so cross-fitting refits the same level); ``model.info.capacity`` holds the levels,
   the held-out curve and the choice.

With one demonstration nothing can be held out: the config's own fields are used and a
warning says so.
"""

from __future__ import annotations

import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from cflow_jax import inference
from cflow_jax._side_by_side import map_side_by_side
from cflow_jax.data.demos import Demos
from cflow_jax.em import _standardized, em_continue, em_init, em_result, fit_standardizer, initial_model
from cflow_jax.emissions.base import HMMConfig
from cflow_jax.emissions.flow_capacity import LEVEL_FIELDS, capacity_from_level, level_config
from cflow_jax.hmm import HMM, emission_log_likes

Array = jax.Array

__all__ = ["CapacitySelection", "demo_folds", "fit_auto_capacity", "search"]


@struct.dataclass
class CapacitySelection:
    """How a capacity was chosen.

    levels: (L, 4) the candidate (gate, input_noise, scale_bound, weight_decay).
    held_out: (L,) held-out log-likelihood per keyframe of each level (data units).
    chosen: () int32 index of the chosen level.
    num_folds: the number of folds (demonstration groups) used.
    """

    levels: Array
    held_out: Array
    chosen: Array
    num_folds: int = struct.field(pytree_node=False, default=0)


def searched_levels(config: HMMConfig) -> tuple:
    """The levels of ``config.capacity_levels`` that apply (the standard base has no Gaussian end)."""
    levels = config.capacity_levels
    if getattr(config, "base", None) == "standard":
        levels = tuple(level for level in levels if level[0] >= 1.0)
    if not levels:
        raise ValueError("no capacity level applies: with base='standard' give capacity_levels with gate 1")
    return levels


def demo_folds(num_sequences: int, groups, max_folds: int) -> np.ndarray:
    """(R,) fold index of every sequence: distinct demo ids dealt round robin (sorted) into
    min(#ids, max_folds) folds. groups None: every sequence is its own demonstration."""
    if groups is None:
        ids = np.arange(num_sequences)
    else:
        ids = np.asarray(groups)
        if ids.shape != (num_sequences,):
            raise ValueError(
                f"groups must give one demonstration id per sequence, shape ({num_sequences},); got shape {ids.shape}"
            )
    unique, inverse = np.unique(ids, return_inverse=True)
    return (inverse % min(len(unique), max_folds)).astype(np.int64)


def _member(config: HMMConfig, key, state_mask, weights, level, shared):
    """One (fold, level) member: init + EM on the weighted batch. -> (model, per-sequence log p(x) (R,))."""
    z, lengths = shared["z"], shared["lengths"]
    k_init, k_em = jax.random.split(key)  # as cj.fit splits its key
    model = initial_model(config, k_init, z, lengths, shared["shift"], shared["scale"], state_mask, seq_weights=weights)
    model = model.replace(emission=model.emission.replace(capacity=capacity_from_level(level, z.dtype)))
    fitted = em_result(em_continue(em_init(model, z, k_em), z, lengths, seq_weights=weights))
    log_likes = emission_log_likes(fitted, shared["x"])
    ll = jax.vmap(inference.log_marginal, in_axes=(None, None, 0, 0))(fitted.log_initial, fitted.log_transition, log_likes, lengths)
    return fitted, ll


_member_jit = jax.jit(_member, static_argnums=0)


@functools.lru_cache(maxsize=None)
def _vmapped(config: HMMConfig):
    """jit(vmap(_member)) over (weights, level) members, one compiled program per config."""
    return jax.jit(jax.vmap(lambda key, mask, w, level, shared: _member(config, key, mask, w, level, shared), in_axes=(None, None, 0, 0, None)))


def default_strategy() -> str:
    """"vmap" (all fold members as one batched program) on accelerators, "loop" on CPU.

    On CPU a batch of flows costs the sum of its members and waits for the slowest one,
    while a loop over one compiled single-member program lets every member stop on its own
    criterion and lets the Gaussian level skip the gradient steps (``lax.cond``); its calls
    run side by side on the CPU's cores (``map_side_by_side``). Both compile one program and
    give the same models.
    """
    return "loop" if jax.default_backend() == "cpu" else "vmap"


def shared_data(demos: Demos) -> dict:
    """The standardised batch every member shares (standardisation fitted on all demos)."""
    shift, scale = fit_standardizer(demos)
    x = jnp.asarray(demos.x)
    return {"z": _standardized(x, shift, scale, demos.mask), "lengths": demos.lengths, "shift": shift, "scale": scale, "x": x}


def _scores(ll: np.ndarray, folds: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """(L,) held-out log-likelihood per keyframe from the fold members' (F, L, R) log p(x)."""
    total = sum(ll[f][:, folds == f].sum(axis=1) for f in range(ll.shape[0]))
    score = total / lengths.sum()
    return np.where(np.isfinite(score), score, -np.inf)


def search(config: HMMConfig, shared: dict, key, state_mask, folds: np.ndarray, strategy: str | None = None):
    """Held-out scores of every level, then the all-demos fit of the best.

    config: a flow config (capacity="auto"); shared: ``shared_data``; state_mask: (K,) bool;
    folds: (R,) ``demo_folds``. Returns (model with capacity="fixed" at the chosen level and
    info.capacity set, its per-sequence training log-likelihoods (R,) in data units).
    """
    strategy = default_strategy() if strategy is None else strategy
    if strategy not in ("vmap", "loop"):
        raise ValueError(f"strategy must be 'vmap' or 'loop'; got {strategy!r}")
    base = config.replace(capacity="fixed")
    dtype = shared["z"].dtype
    num_folds = int(folds.max()) + 1
    state_mask = jnp.asarray(state_mask)
    if num_folds < 2:
        warnings.warn(
            "capacity='auto' needs at least 2 demonstrations to hold one out; fitting the config's own "
            f"capacity (flow_gate={config.flow_gate}, input_noise={config.input_noise}, "
            f"scale_bound={config.scale_bound}); pass groups= with demo ids, or set capacity='fixed' to silence this",
            stacklevel=4,
        )
        levels = (tuple(getattr(config, f) for f in LEVEL_FIELDS),)
        scores, chosen = np.full(1, np.nan), 0
    else:
        levels = searched_levels(config)
        weights = np.repeat(np.stack([folds != f for f in range(num_folds)]), len(levels), axis=0).astype(dtype)
        member_levels = np.tile(np.asarray(levels, dtype), (num_folds, 1))
        if strategy == "vmap":
            ll = _vmapped(base)(key, state_mask, jnp.asarray(weights), jnp.asarray(member_levels), shared)[1]
        else:
            ll = map_side_by_side(lambda wl: np.asarray(_member_jit(base, key, state_mask, jnp.asarray(wl[0]), jnp.asarray(wl[1]), shared)[1]),
                                  list(zip(weights, member_levels)))
        ll = np.asarray(ll, np.float64).reshape(num_folds, len(levels), -1)
        scores = _scores(ll, folds, np.asarray(shared["lengths"]))
        chosen = int(np.argmax(scores))
    model, train_ll = _member_jit(base, key, state_mask, jnp.ones(folds.shape, dtype), jnp.asarray(levels[chosen], dtype), shared)
    selection = CapacitySelection(
        levels=jnp.asarray(levels, dtype),
        held_out=jnp.asarray(scores, dtype),
        chosen=jnp.asarray(chosen, jnp.int32),
        num_folds=max(num_folds, 1),
    )
    model = model.replace(config=base.replace(**level_config(base, levels[chosen])), info=model.info.replace(capacity=selection))
    return model, train_ll


def fit_auto_capacity(config: HMMConfig, demos: Demos, key, groups=None, strategy: str | None = None) -> HMM:
    """``cj.fit`` with capacity="auto" (see the module docstring). demos: validated Demos; key: PRNGKey.

    Returns the all-demos model of the chosen level, its config set to that level
    (capacity="fixed") and ``info.capacity`` a CapacitySelection.
    """
    folds = demo_folds(len(demos), groups, config.capacity_folds)
    model, _ = search(config, shared_data(demos), key, np.ones(config.num_states, bool), folds, strategy)
    return model
