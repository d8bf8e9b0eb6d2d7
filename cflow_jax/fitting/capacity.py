"""Choosing a flow's capacity on held-out demonstrations (``capacity="auto"``).

A C-FlowHMM's flexibility is four traced numbers (``emissions.flow_capacity``: the coupling
gate, input noise, scale bound and weight decay). ``CFlowHMMConfig.capacity_levels`` is a
path of such levels, from the Gaussian HMM (gate 0: couplings held at the identity, the
affine layer fitted in closed form) to a sharp flow. Which one suits a data set depends on
how much data there is, so it is chosen from the data:

1. the demonstrations (``groups``: one id per sequence; without ids every sequence is its
   own demonstration) are dealt round robin into F = min(#demos, capacity_folds) folds;
2. the levels are fitted in order; for a level, every fold's model is fitted on the other
   folds: ONE compiled member program for every fold and level (a fold leaves sequences out
   by giving them weight 0 in EM, so all members share the padded batch; each member has
   the standardisation of its own training sequences, and a keyframe's input noise depends
   only on its own key, so a member IS ``cj.fit`` of the level on those sequences, to float
   rounding, for every start that draws nothing over the batch: ``fold_members_are_fits``);
3. a level's score is the held-out log-likelihood per keyframe, summed over every held-out
   sequence of every fold; the search stops once ``capacity_patience`` levels have been
   *clearly* worse than the best before them: below it by more than ``capacity_stop.STOP_Z`` standard
   errors of the paired per-sequence difference (levels run from the Gaussian end to the
   sharpest flow, so one that overfits is followed by ones that overfit more, and is far
   below; a level within the noise of the best is no evidence of that, and the search goes
   on); the best level wins (ties: the earlier, lower-capacity level);
4. the model returned is that level fitted on all demos. It equals
   ``cj.fit(config.replace(capacity="fixed", **chosen level), demos, key)`` and its config
   says so (so cross-fitting refits the same level); ``model.info.capacity`` holds the levels,
   the held-out curve, the choice and the chosen level's fold models (``FoldFits``), which a
   cross-fitted monitor of the same folds, config and key uses instead of refitting them
   (kept only where a fold member is such a fit).

With one demonstration nothing can be held out: the config's own fields are used and a
warning says so.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from cflow_jax import inference
from cflow_jax._utils.fit_compile import fit_jit
from cflow_jax._utils.host_arrays import take_tree
from cflow_jax._utils.progress import steps
from cflow_jax._utils.side_by_side import map_side_by_side
from cflow_jax.data.demos import Demos, length_mask
from cflow_jax.em.loop import em_continue, em_init, em_result, fit_standardizer, initial_model, standardized
from cflow_jax.emissions.base import HMMConfig
from cflow_jax.emissions.flow_capacity import LEVEL_FIELDS, capacity_from_level, describe_level, level_config
from cflow_jax.fitting.capacity_stop import RACE_FOLDS, RACE_MIN_DEMOS, can_race, clearly_worse, held_out_per_sequence, raced_out  # noqa: F401 (RACE_MIN_DEMOS re-exported)
from cflow_jax.model.hmm import HMM, emission_log_likes
from cflow_jax.results.capacity_selection import (  # noqa: F401 (re-exported: the search's record)
    CapacitySelection, FoldFits, data_fingerprint, fold_fit_key, without_fold_fits,
)


Array = jax.Array

__all__ = [
    "CapacitySelection", "FoldFits", "data_fingerprint", "demo_folds", "demo_index", "fit_auto_capacity", "fit_members", "fold_fit_key",
    "fold_member", "fold_members_are_fits", "member_config", "search", "without_fold_fits",
]


def fold_members_are_fits(config: HMMConfig) -> bool:
    """Whether a fold member of ``config`` is ``cj.fit`` of its level on the fold's training demos
    (so its model may stand in for that fit): nothing at the start may draw over the whole
    batch's points, which k-means starts (init="kmeans") and mixtures (base_components,
    num_components > 1: seeds drawn over the keyframes) do."""
    return config.init == "segments" and getattr(config, "base_components", 1) == 1 and getattr(config, "num_components", 1) == 1


def searched_levels(config: HMMConfig) -> tuple:
    """The levels of ``config.capacity_levels`` that apply (the standard base has no Gaussian end)."""
    levels = config.capacity_levels
    if getattr(config, "base", None) == "standard":
        levels = tuple(level for level in levels if level[0] >= 1.0)
    if not levels:
        raise ValueError("no capacity level applies: with base='standard' give capacity_levels with gate 1")
    return levels


def demo_index(num_sequences: int, groups) -> np.ndarray:
    """(R,) int index of every sequence's demonstration (0..#demos-1, by sorted id); groups None:
    every sequence is its own demonstration."""
    if groups is None:
        return np.arange(num_sequences, dtype=np.int64)
    ids = np.asarray(groups)
    if ids.shape != (num_sequences,):
        raise ValueError(f"groups must give one demonstration id per sequence, shape ({num_sequences},); got shape {ids.shape}")
    return np.unique(ids, return_inverse=True)[1].astype(np.int64).reshape(num_sequences)


def demo_folds(num_sequences: int, groups, max_folds: int) -> np.ndarray:
    """(R,) fold index of every sequence: distinct demo ids dealt round robin (sorted) into
    min(#ids, max_folds) folds. groups None: every sequence is its own demonstration."""
    index = demo_index(num_sequences, groups)
    return (index % min(int(index.max()) + 1, max_folds)).astype(np.int64)


def _member(config: HMMConfig, key, state_mask, weights, level, shift, scale, shared):
    """One (fold, level) member: init + EM on the weighted batch, standardised by (shift, scale)
    (D,) of its own training sequences. -> (model, per-sequence log p(x) (R,))."""
    x, lengths = shared["x"], shared["lengths"]
    z = standardized(x, shift, scale, length_mask(lengths, x.shape[1]))
    k_init, k_em = jax.random.split(key)  # as cj.fit splits its key
    model = initial_model(config, k_init, z, lengths, shift, scale, state_mask, seq_weights=weights)
    model = model.replace(emission=model.emission.replace(capacity=capacity_from_level(level, z.dtype)))
    fitted = em_result(em_continue(em_init(model, z, k_em), z, lengths, seq_weights=weights))
    log_likes = emission_log_likes(fitted, x)
    ll = jax.vmap(inference.log_marginal, in_axes=(None, None, 0, 0))(fitted.log_initial, fitted.log_transition, log_likes, lengths)
    return fitted, ll


# One program for every fold and level of a config (the level is a traced value), compiled
# with the fit programs' options: it is compiled once per search and run a few times.
_member_jit = fit_jit(_member, static_argnums=0)


def member_config(config: HMMConfig) -> HMMConfig:
    """The member program's static config: ``config`` with capacity="fixed" and the level fields at
    their defaults. The level is a traced argument, so every level of a config (the search's, and
    a chosen level's later fits, ``fit_subsets``) runs one compiled program."""
    defaults = {f.name: f.default for f in dataclasses.fields(config) if f.name in LEVEL_FIELDS}
    return config.replace(capacity="fixed", **defaults)


@functools.lru_cache(maxsize=None)
def _vmapped(config: HMMConfig):
    """jit(vmap(_member)) over (weights, level, shift, scale) members, one compiled program per config."""
    return jax.jit(jax.vmap(lambda key, mask, *member: _member(config, key, mask, *member), in_axes=(None, None, 0, 0, 0, 0, None)))


def default_strategy() -> str:
    """"vmap" (a level's fold members as one batched program) on accelerators, "loop" on CPU.

    On CPU a batch of flows costs the sum of its members and waits for the slowest one,
    while a loop over one compiled single-member program lets every member stop on its own
    criterion and lets the Gaussian level skip the gradient steps (``lax.cond``); its calls
    run side by side on the CPU's cores (``map_side_by_side``). Both compile one program and
    give the same models.
    """
    return "loop" if jax.default_backend() == "cpu" else "vmap"


def shared_data(demos: Demos) -> dict:
    """The raw padded batch every member shares (each standardises it with its own shift and scale)."""
    return {"x": jnp.asarray(demos.x), "lengths": jnp.asarray(demos.lengths)}


def fit_members(base: HMMConfig, key, state_mask, members: list, shared: dict, strategy: str, compiled: bool) -> list:
    """[(model, (R,) log p(x))] of members [(weights, level, shift, scale)]; compiled: the
    member program has run before (so no call needs to run alone to compile it)."""
    if strategy == "vmap":
        stacked = [jnp.stack(column) for column in zip(*members)]
        models, ll = _vmapped(base)(key, state_mask, *stacked, shared)
        ll = np.asarray(ll)
        return [(take_tree(models, i), ll[i]) for i in range(len(members))]
    return map_side_by_side(lambda m: jax.block_until_ready(_member_jit(base, key, state_mask, *m, shared)), members, first_alone=not compiled)


def fold_member(host: Demos, train: np.ndarray, level, dtype) -> tuple:
    """(weights, level, shift, scale) of the member fitted on the sequences ``train`` (R,) bool;
    host: the demos as numpy arrays (no device op per fold)."""
    shift, scale = fit_standardizer(host[np.flatnonzero(train)])
    return np.asarray(train, dtype), np.asarray(level, dtype), shift, scale


def _held_out_curve(base: HMMConfig, key, state_mask, host: Demos, folds: np.ndarray, levels, shared: dict, strategy: str, patience: int,
                    progress: bool = False, race: bool = True, demo_of: np.ndarray | None = None):
    """The levels fitted in order on every fold until ``patience`` levels have been clearly
    worse than the best before them (``clearly_worse``; a level within the noise of the best
    neither wins nor counts). Returns (scores (L,), NaN where not fitted on every fold; {level:
    [(fold model, (R,) log p(x))]}; {level: (all-demos model, (R,) log p(x))} of the levels
    already refitted; {level: (folds fitted, held out per keyframe on them)} of the levels
    raced out).

    After the first level, a level's first ``RACE_FOLDS`` folds are fitted first; when it is
    already clearly worse than the best on the demonstrations they hold out (``raced_out``;
    demo_of: (R,) demonstration index of each sequence, default each its own) its other folds
    are not fitted and it counts as clearly worse. With strategy "vmap" every fold is
    fitted at once and the same test decides, so both strategies choose alike.
    Beside a level's first folds the best level so far is fitted on all demos: it is the model
    the search returns when this level does not beat it (the usual last level), so that fit runs
    while a core would wait for the slowest fold instead of after them. progress: a bar over
    the levels, each with its held-out score; race=False: every level on every fold (a study of
    the full curve).
    """
    dtype = shared["x"].dtype
    num_folds = len(np.unique(folds))
    total_length = np.asarray(host.lengths).sum()
    lengths = np.asarray(host.lengths)
    demo_of = np.arange(len(folds)) if demo_of is None else np.asarray(demo_of)
    race = race and can_race(folds, demo_of)
    scores = np.full(len(levels), np.nan)
    fitted, refits, held_out, raced = {}, {}, {}, {}
    best, stale, best_level = -np.inf, 0, None
    with steps(len(levels), progress, desc=f"capacity search, {num_folds} folds per level") as bar:
        for i, level in enumerate(levels):
            racing = race and best_level is not None
            rounds = [range(RACE_FOLDS), range(RACE_FOLDS, num_folds)] if racing and strategy == "loop" else [range(num_folds)]
            leader = int(np.nanargmax(scores)) if np.isfinite(best) else None
            spare = leader is not None and leader not in refits
            out = []
            for r, fold_ids in enumerate(rounds):
                members = [fold_member(host, folds != f, level, dtype) for f in fold_ids]
                if spare and r == 0:
                    members.append(fold_member(host, np.ones(len(folds), bool), levels[leader], dtype))
                done = fit_members(base, key, state_mask, members, shared, strategy, compiled=i > 0)
                if spare and r == 0:
                    refits[leader] = done.pop()
                out += done
                first = held_out_per_sequence(out[:RACE_FOLDS], folds) if racing and r == 0 else None
                if first is not None and raced_out(first, held_out[best_level], folds, demo_of, RACE_FOLDS):
                    seen = folds < RACE_FOLDS
                    raced[i] = (RACE_FOLDS, float(first[seen].sum() / lengths[seen].sum()))
                    break
            fitted[i] = out
            if i in raced:
                stale += 1
                described = f"clearly worse on its first {RACE_FOLDS} folds ({raced[i][1]:.3f} nats per keyframe); not fitted on the others"
            else:
                held_out[i] = held_out_per_sequence(out, folds)
                held = held_out[i].sum()
                scores[i] = held / total_length if np.isfinite(held) else -np.inf
                if scores[i] > best:
                    stale, best, best_level = 0, scores[i], i
                elif clearly_worse(held_out[i], held_out[best_level]):
                    stale += 1
                described = f"held out {scores[i]:.3f} nats per keyframe"
            if bar is not None:
                bar.update(1)
                bar.set_postfix_str(f"level {i} ({describe_level(level)}): {described}")
            if stale >= patience and np.isfinite(best):
                break
    return scores, fitted, refits, raced


def search(config: HMMConfig, demos: Demos, key, state_mask, folds: np.ndarray, strategy: str | None = None, shared: dict | None = None,
           keep_fold_fits: bool = True, progress: bool = False, demo_of: np.ndarray | None = None):
    """Held-out scores of the levels (in order, until ``capacity_patience`` levels in a row do
    not improve), then the all-demos fit of the best.

    config: a flow config (capacity="auto"); demos: the training Demos; state_mask: (K,) bool;
    folds: (R,) ``demo_folds``; shared: ``shared_data(demos)`` if already built; keep_fold_fits:
    keep the chosen level's fold models in info.capacity.fold_fits (False: a caller that drops
    them anyway, e.g. a sweep member, skips their keys); progress: a bar over the levels; demo_of:
    (R,) ``demo_index`` of each sequence (default: each its own demonstration). Returns (model
    with capacity="fixed" at the chosen level and info.capacity set, its per-sequence training
    log-likelihoods (R,) in data units).
    """
    strategy = default_strategy() if strategy is None else strategy
    if strategy not in ("vmap", "loop"):
        raise ValueError(f"strategy must be 'vmap' or 'loop'; got {strategy!r}")
    shared = shared_data(demos) if shared is None else shared
    host = Demos(x=np.asarray(demos.x), lengths=np.asarray(demos.lengths))
    base = member_config(config)
    dtype = shared["x"].dtype
    num_folds = int(folds.max()) + 1
    state_mask = jnp.asarray(state_mask)
    fold_models, refits, raced = None, {}, {}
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
        scores, fitted, refits, raced = _held_out_curve(base, key, state_mask, host, folds, levels, shared, strategy,
                                                        config.capacity_patience, progress, demo_of=demo_of)
        chosen = int(np.argmax(np.where(np.isnan(scores), -np.inf, scores)))
        fold_models = [m for m, _ in fitted[chosen]]
    chosen_config = config.replace(capacity="fixed", **level_config(config, levels[chosen]))
    if chosen in refits:
        model, train_ll = refits[chosen]
    else:
        model, train_ll = _member_jit(base, key, state_mask, *fold_member(host, np.ones(len(folds), bool), levels[chosen], dtype), shared)
    fold_fits = None
    if keep_fold_fits and fold_models is not None and fold_members_are_fits(config):
        trains = [host[np.flatnonzero(folds != f)] for f in range(num_folds)]
        fold_fits = FoldFits(
            models=tuple(m.replace(config=chosen_config) for m in fold_models),
            keys=tuple(fold_fit_key(chosen_config, t, key) for t in trains),
        )
    selection = CapacitySelection(
        levels=jnp.asarray(levels, dtype),
        held_out=jnp.asarray(scores, dtype),
        chosen=jnp.asarray(chosen, jnp.int32),
        num_folds=max(num_folds, 1),
        fold_fits=fold_fits,
        raced=tuple((i, *raced[i]) for i in sorted(raced)),
    )
    return model.replace(config=chosen_config, info=model.info.replace(capacity=selection)), train_ll


def fit_auto_capacity(config: HMMConfig, demos: Demos, key, groups=None, strategy: str | None = None, progress: bool = False) -> HMM:
    """``cj.fit`` with capacity="auto" (see the module docstring). demos: validated Demos; key: PRNGKey;
    progress: a bar over the levels.

    Returns the all-demos model of the chosen level, its config set to that level
    (capacity="fixed") and ``info.capacity`` a CapacitySelection.
    """
    folds = demo_folds(len(demos), groups, config.capacity_folds)
    model, _ = search(config, demos, key, np.ones(config.num_states, bool), folds, strategy, progress=progress,
                      demo_of=demo_index(len(demos), groups))
    return model
