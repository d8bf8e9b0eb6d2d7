"""Hidden-state sweeps: every (K, seed) model of a sweep fitted by one compiled program.

Every member is padded to K_max = max(num_states) states; the states beyond a member's
own K are inactive (``state_mask`` False: -inf initial and incoming-transition
log-probabilities, zero posteriors, untouched emission slots), so all members share
their shapes and are fitted together by ``vmap`` of ``initial_model`` + EM. A member of
the sweep is the same model as ``cj.fit(cfg.replace(num_states=K), demos,
key=jax.random.PRNGKey(seed))`` (to float rounding): same standardisation, same keys,
same initialisation, same iterations. ``lax.while_loop`` under ``vmap`` runs until the
last member stops and freezes every member from the iteration its own criterion holds.

With ``devices``, the member axis is split over a 1-D ``jax.sharding.Mesh`` (``shard_map``:
each device runs its own members' loop, no communication between iterations); the
member count is padded to a multiple of the device count.
"""

from __future__ import annotations

import math
import sys
import warnings
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from cflow_jax import inference
from cflow_jax._memory_maps import release_if_crowded
from cflow_jax._progress import progress_bar
from cflow_jax._validation import as_demos, check_feature_dim, check_num_states, warn_identical_seeds
from cflow_jax.data.demos import Demos
from cflow_jax.em import _standardized, em_continue, em_done, em_init, em_result, fit_standardizer, initial_model
from cflow_jax.emissions import family_of
from cflow_jax.emissions.base import HMMConfig
from cflow_jax.emissions.flow_capacity import level_config
from cflow_jax.hmm import HMM, emission_log_likes

Array = jax.Array

__all__ = ["SweepResult", "sweep", "select_states"]


@struct.dataclass
class SweepResult:
    """The models of a hidden-state sweep and their scores.

    models: one HMM pytree whose array leaves have leading axes (len(num_states),
        len(seeds)); its config has num_states = K_max and each member's ``state_mask``
        marks its own K active states (the first K).
    train_log_likelihood: (len(num_states), len(seeds)) mean per-demo forward
        log-likelihood of the training demos under each fitted member (data units).
    held_out_log_likelihood: the same on the held-out demos, or None.
    num_states, seeds: the sweep's grid (tuples of int).
    """

    models: HMM
    train_log_likelihood: Array
    held_out_log_likelihood: Array | None
    num_states: tuple = struct.field(pytree_node=False)
    seeds: tuple = struct.field(pytree_node=False)

    @property
    def config(self) -> HMMConfig:
        """The members' shared config (num_states = K_max)."""
        return self.models.config

    @property
    def iterations(self) -> Array:
        """(len(num_states), len(seeds)) int32: EM iterations of each member."""
        return self.models.info.iterations

    @property
    def converged(self) -> Array:
        """(len(num_states), len(seeds)) bool: the convergence criterion (not the cap) stopped it."""
        return self.models.info.converged

    def _index(self, num_states: int, seed: int) -> tuple[int, int]:
        if num_states not in self.num_states:
            raise ValueError(f"num_states={num_states} is not in this sweep; it has {list(self.num_states)}")
        if seed not in self.seeds:
            raise ValueError(f"seed={seed} is not in this sweep; it has {list(self.seeds)}")
        return self.num_states.index(num_states), self.seeds.index(seed)

    def padded_model(self, num_states: int, seed: int) -> HMM:
        """One member as stored: K_max state slots, the first ``num_states`` active."""
        i, j = self._index(num_states, seed)
        return jax.tree_util.tree_map(lambda leaf: leaf[i, j], self.models)

    def model(self, num_states: int, seed: int) -> HMM:
        """One member as an ordinary model with exactly ``num_states`` states (config.num_states = K).

        It scores, samples and saves like the model ``cj.fit`` returns for that K and
        ``key=jax.random.PRNGKey(seed)``; a flow member's config names its own capacity
        (capacity="fixed" at the level its emission carries, as ``cj.fit`` returns it).
        """
        return _with_own_capacity(select_states(self.padded_model(num_states, seed), num_states))

    def best(self, by: str = "held_out") -> tuple[int, int]:
        """(num_states, seed) of the member with the highest mean log-likelihood.

        by: "held_out" (needs held-out demos) or "train".
        """
        if by not in ("held_out", "train"):
            raise ValueError(f"by must be 'held_out' or 'train'; got {by!r}")
        scores = self.held_out_log_likelihood if by == "held_out" else self.train_log_likelihood
        if scores is None:
            raise ValueError("this sweep has no held-out scores: pass held_out= to cj.sweep, or use by='train'")
        scores = np.where(np.isfinite(np.asarray(scores)), np.asarray(scores), -np.inf)
        i, j = np.unravel_index(int(np.argmax(scores)), scores.shape)
        return self.num_states[i], self.seeds[j]

    def __repr__(self) -> str:
        return (
            f"SweepResult({type(self.config).__name__}, num_states={list(self.num_states)}, "
            f"seeds={list(self.seeds)}, held_out={self.held_out_log_likelihood is not None})"
        )


# ----------------------------------------------------------------------------------------
# Pulling one member out with exactly K states.


def _family_module(config: HMMConfig):
    return sys.modules.get(family_of(config).log_prob.__module__)


def _abstract_emission(config: HMMConfig, num_features: int, dtype):
    family = family_of(config)
    k = config.num_states
    x = jax.ShapeDtypeStruct((4 * k, num_features), dtype)
    w = jax.ShapeDtypeStruct((4 * k, k), dtype)
    return jax.eval_shape(lambda x, w: family.init_params(config, jax.random.PRNGKey(0), x, w), x, w)


def _slice_emission(padded, padded_abstract, target_abstract, num_states: int, num_slots: int, align: str):
    """Removes the inactive slots from every leaf axis whose size depends on K.

    align: "leading" drops entries num_states..num_slots-1 of such an axis (state codes
    first), "trailing" drops its last num_slots - num_states entries (state codes last).
    The two agree on pure state axes (size K).
    """
    drop = num_slots - num_states
    leaves, treedef = jax.tree_util.tree_flatten(padded)
    have = jax.tree_util.tree_leaves(padded_abstract)
    want, want_def = jax.tree_util.tree_flatten(target_abstract)
    if want_def != treedef or len(have) != len(leaves):
        return None
    out = []
    for leaf, h, w in zip(leaves, have, want):
        leaf = jnp.asarray(leaf)
        if tuple(h.shape) != tuple(leaf.shape) or len(h.shape) != len(w.shape):
            return None
        for axis, (a, b) in enumerate(zip(h.shape, w.shape)):
            if a == b:
                continue
            if a - b != drop:
                return None
            if align == "leading" or a == num_slots:
                keep = np.r_[0:num_states, num_slots:a]
            else:
                keep = np.arange(b)
            leaf = jnp.take(leaf, jnp.asarray(keep), axis=axis)
        out.append(leaf)
    return jax.tree_util.tree_unflatten(treedef, out)


def _only_state_axes(padded_abstract, target_abstract, num_states: int, num_slots: int) -> bool:
    have = jax.tree_util.tree_leaves(padded_abstract)
    want = jax.tree_util.tree_leaves(target_abstract)
    if len(have) != len(want):
        return False
    for h, w in zip(have, want):
        if len(h.shape) != len(w.shape):
            return False
        for a, b in zip(h.shape, w.shape):
            if a != b and (a, b) != (num_slots, num_states):
                return False
    return True


def _sliced_model(model: HMM, config: HMMConfig, emission, num_states: int) -> HMM:
    return HMM(
        config=config,
        log_initial=model.log_initial[:num_states],
        log_transition=model.log_transition[:num_states, :num_states],
        log_end=model.log_end[:num_states],
        emission=emission,
        shift=model.shift,
        scale=model.scale,
        state_mask=model.state_mask[:num_states],
        info=model.info,
    )


def select_states(model: HMM, num_states: int) -> HMM:
    """A padded model (its first ``num_states`` states active) as a model with exactly that many states.

    The emission parameters lose their inactive slots. An emission family may define
    ``select_states(config, params, num_states) -> params`` in its module; otherwise every
    parameter axis whose size grows with K loses its inactive entries. Axes of exactly
    K_max entries (one per state, as in every family here) are sliced to their first K;
    other K-dependent axes (e.g. a kernel over [x, one_hot(k)]) are sliced both ways and
    checked against the padded model's log-probabilities (if no slicing reproduces them,
    the padded model is returned with a warning).
    """
    slots = model.num_states
    mask = np.asarray(model.state_mask)
    if num_states == slots:
        return model
    if not (mask[:num_states].all() and not mask[num_states:].any()):
        raise ValueError(f"the model's active states are not its first {num_states} slots")
    config = model.config.replace(num_states=num_states)
    family = family_of(model.config)
    module = _family_module(model.config)
    dtype = model.shift.dtype
    d = model.num_features
    candidates = []
    if module is not None and hasattr(module, "select_states"):
        candidates.append(lambda: module.select_states(model.config, model.emission, num_states))
    padded_abstract = _abstract_emission(model.config, d, dtype)
    target_abstract = _abstract_emission(config, d, dtype)
    if _only_state_axes(padded_abstract, target_abstract, num_states, slots):
        # Every K-dependent axis has exactly K_max entries (one per state): slice them, no check needed.
        emission = _slice_emission(model.emission, padded_abstract, target_abstract, num_states, slots, "leading")
        if emission is not None and not candidates:
            return _sliced_model(model, config, emission, num_states)
    for align in ("leading", "trailing"):
        candidates.append(lambda align=align: _slice_emission(model.emission, padded_abstract, target_abstract, num_states, slots, align))
    probe = jax.random.normal(jax.random.PRNGKey(0), (32, d), dtype)
    want = np.asarray(family.log_prob(model.config, model.emission, probe))[:, :num_states]
    tol = 1e-4 if dtype == jnp.float32 else 1e-8
    for make in candidates:
        emission = make()
        if emission is None:
            continue
        got = np.asarray(family.log_prob(config, emission, probe))
        if got.shape == want.shape and np.allclose(got, want, rtol=tol, atol=tol * (1 + np.abs(want).max())):
            return _sliced_model(model, config, emission, num_states)
    warnings.warn(
        f"could not remove the inactive state slots of a {type(model.config).__name__} member; "
        f"returning it with {slots} slots of which {num_states} are active (define select_states in its family module)",
        stacklevel=2,
    )
    return model


def _with_own_capacity(model: HMM) -> HMM:
    capacity = getattr(model.emission, "capacity", None)
    if capacity is None or not hasattr(model.config, "capacity"):
        return model
    config = model.config.replace(capacity="fixed", **level_config(model.config, capacity.as_level()))
    return model.replace(config=config)


# ----------------------------------------------------------------------------------------
# The compiled program.


def _mean_log_likelihood(model: HMM, x: Array, lengths: Array) -> Array:
    log_likes = emission_log_likes(model, x)
    lm = jax.vmap(inference.log_marginal, in_axes=(None, None, 0, 0))(model.log_initial, model.log_transition, log_likes, lengths)
    return jnp.mean(lm)


_mean_log_likelihood_jit = jax.jit(_mean_log_likelihood)


def _member_init(config, key, state_mask, shared):
    z, lengths, shift, scale = shared["z"], shared["lengths"], shared["shift"], shared["scale"]
    k_init, k_em = jax.random.split(key)  # as cj.fit does with key=PRNGKey(seed)
    model = initial_model(config, k_init, z, lengths, shift, scale, state_mask)
    return em_init(model, z, k_em)


def _member_scores(state, shared):
    model = em_result(state)
    train = _mean_log_likelihood(model, shared["x"], shared["lengths"])
    held = _mean_log_likelihood(model, shared["held_x"], shared["held_lengths"]) if "held_x" in shared else None
    return model, train, held


def _program(config: HMMConfig, stage: str):
    """The per-shard function of a stage: 'all' (init + EM + scores), 'init', 'continue', 'scores'."""

    def init(members, shared):
        return jax.vmap(lambda k, m: _member_init(config, k, m, shared))(members["key"], members["state_mask"])

    def cont(states, shared, stop_at):
        return jax.vmap(lambda s: em_continue(s, shared["z"], shared["lengths"], stop_at))(states)

    def scores(states, shared):
        return jax.vmap(lambda s: _member_scores(s, shared))(states)

    if stage == "all":
        return lambda members, shared: scores(cont(init(members, shared), shared, config.max_iters), shared)
    return {"init": init, "continue": cont, "scores": scores}[stage]


_COMPILED: dict = {}


def _compiled(config: HMMConfig, stage: str, mesh: Mesh | None):
    """jit (one device) or jit(shard_map) (a mesh) of a stage; cached per config, stage and mesh."""
    cache_key = (config, stage, None if mesh is None else (tuple(d.id for d in mesh.devices.flat), mesh.axis_names))
    fn = _COMPILED.get(cache_key)
    if fn is None:
        body = _program(config, stage)
        if mesh is None:
            fn = jax.jit(body)
        else:
            member = P("members")
            in_specs = {"all": (member, P()), "init": (member, P()), "continue": (member, P(), P()), "scores": (member, P())}[stage]
            fn = jax.jit(jax.shard_map(body, mesh=mesh, in_specs=in_specs, out_specs=member, check_vma=False))
        _COMPILED[cache_key] = fn
    return fn


def _put(tree, sharding):
    """Places host arrays as global arrays with the given sharding (works on several hosts)."""
    if sharding is None:
        return jax.tree_util.tree_map(jnp.asarray, tree)

    def one(a):
        a = np.asarray(a)
        return jax.make_array_from_callback(a.shape, sharding, lambda index: a[index])

    return jax.tree_util.tree_map(one, tree)


def _to_host(tree):
    """Brings (possibly multi-host) results to every host as numpy arrays."""
    leaves = jax.tree_util.tree_leaves(tree)
    if all(getattr(leaf, "is_fully_addressable", True) for leaf in leaves):
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)


def _grid(values, name: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in values)
    except TypeError:
        values = (int(values),)
    if not values:
        raise ValueError(f"{name} is empty: give at least one value")
    if len(set(values)) != len(values):
        raise ValueError(f"{name} has repeated values: {list(values)}")
    return values


def sweep(
    cfg: HMMConfig,
    demos,
    num_states: Sequence[int] = range(3, 10),
    seeds: Sequence[int] = range(5),
    held_out=None,
    devices: Sequence[Any] | None = None,
    progress: bool = False,
    groups=None,
) -> SweepResult:
    """Fits one model per (K, seed) pair by one compiled, vmapped program.

    cfg: the model kind and its EM settings (its num_states is ignored).
    demos: training Demos or a list of (T_i, D) arrays; the standardisation is fitted on
        them once and shared by every member.
    num_states, seeds: the grid. Member (K, seed) equals
        ``cj.fit(cfg.replace(num_states=K), demos, key=jax.random.PRNGKey(seed))``.
    held_out: optional Demos scored by every member (``held_out_log_likelihood``).
    devices: e.g. ``jax.devices()``: the members are split over these devices (a 1-D mesh,
        member count padded to a multiple of the device count). None: the default device.
    progress: a progress bar (EM runs in chunks between which the bar advances).
    groups: (R,) demonstration ids for flow configs with capacity="auto": every member then
        chooses its capacity as ``cj.fit`` does (``cflow_jax.capacity``; one compiled member
        program looped over members on CPU, members batched on accelerators; devices unused).
    Returns a SweepResult; ``res.model(num_states=K, seed=s)`` is one member as an ordinary model.
    """
    if not isinstance(cfg, HMMConfig):
        raise ValueError(f"cfg must be a model config such as GaussianHMMConfig; got {type(cfg).__name__}")
    demos = as_demos(demos)
    num_states = _grid(num_states, "num_states")
    seeds = _grid(seeds, "seeds")
    warn_identical_seeds(cfg, seeds)
    for k in num_states:
        check_num_states(k, demos)
    release_if_crowded()
    k_max = max(num_states)
    config = cfg.replace(num_states=k_max)
    if cfg.chooses_capacity:
        return _auto_capacity_sweep(config, demos, num_states, seeds, held_out, groups, progress)
    if groups is not None:
        raise ValueError("groups is used only by capacity='auto' flow configs")

    shift, scale = fit_standardizer(demos)
    x = jnp.asarray(demos.x)
    shared = {
        "z": _standardized(x, shift, scale, demos.mask),
        "lengths": demos.lengths,
        "shift": shift,
        "scale": scale,
        "x": x,
    }
    if held_out is not None:
        held_out = as_demos(held_out)
        check_feature_dim(demos.num_features, held_out)
        shared["held_x"] = jnp.asarray(held_out.x, x.dtype)
        shared["held_lengths"] = held_out.lengths

    grid_k = np.repeat(np.asarray(num_states), len(seeds))
    grid_seed = np.tile(np.asarray(seeds), len(num_states))
    members = {
        "key": np.stack([np.asarray(jax.random.PRNGKey(int(s))) for s in grid_seed]),
        "state_mask": np.arange(k_max)[None, :] < grid_k[:, None],
    }
    count = len(grid_k)

    mesh = None
    member_sharding = shared_sharding = None
    if devices is not None:
        devices = list(devices)
        if not devices:
            raise ValueError("devices is empty: pass e.g. jax.devices() or None")
        mesh = Mesh(np.asarray(devices), ("members",))
        member_sharding, shared_sharding = NamedSharding(mesh, P("members")), NamedSharding(mesh, P())
        pad = (-count) % len(devices)
        if pad:  # extra copies of member 0, dropped afterwards
            members = {k: np.concatenate([v, np.repeat(v[:1], pad, axis=0)]) for k, v in members.items()}
    members = _put(members, member_sharding)
    shared = _put(jax.device_get(shared), shared_sharding)

    if not progress:
        model, train, held = _compiled(config, "all", mesh)(members, shared)
    else:
        chunk = max(1, math.ceil(config.max_iters / 20))
        with progress_bar(config.max_iters, desc=f"sweep {type(cfg).__name__} x{count}") as bar:
            states = _compiled(config, "init", mesh)(members, shared)
            cont = _compiled(config, "continue", mesh)
            done_iters = 0
            while True:
                it = np.asarray(_to_host(states.iteration))[:count]
                finished = np.asarray(_to_host(em_done(states, config)))[:count]
                bar.update(int(it.max()) - done_iters)
                done_iters = int(it.max())
                bar.set_postfix(running=int((~finished).sum()))
                if finished.all():
                    break
                stop_at = _put(np.asarray(done_iters + chunk, np.int32), shared_sharding)
                states = cont(states, shared, stop_at)
            model, train, held = _compiled(config, "scores", mesh)(states, shared)

    model, train, held = _to_host((model, train, held))
    shape = (len(num_states), len(seeds))

    def grid(leaf):
        leaf = np.asarray(leaf)[:count]
        return jnp.asarray(leaf.reshape(shape + leaf.shape[1:]))

    return SweepResult(
        models=jax.tree_util.tree_map(grid, model),
        train_log_likelihood=grid(train),
        held_out_log_likelihood=None if held is None else grid(held),
        num_states=num_states,
        seeds=seeds,
    )


def _auto_capacity_sweep(config: HMMConfig, demos: Demos, num_states, seeds, held_out, groups, progress: bool) -> SweepResult:
    """Every (K, seed) member chooses its capacity on held-out demos (``capacity.search``)."""
    from cflow_jax import capacity

    shared = capacity.shared_data(demos)
    folds = capacity.demo_folds(len(demos), groups, config.capacity_folds)
    if held_out is not None:
        held_out = as_demos(held_out)
        check_feature_dim(demos.num_features, held_out)
        held_x = jnp.asarray(held_out.x, shared["x"].dtype)
    members, train, held = [], [], []
    with progress_bar(len(num_states) * len(seeds), enabled=progress, desc=f"sweep {type(config).__name__} (capacity auto)") as bar:
        for k in num_states:
            for seed in seeds:
                model, train_ll = capacity.search(config, shared, jax.random.PRNGKey(int(seed)), np.arange(config.num_states) < k, folds)
                model = model.replace(config=config)
                members.append(model)
                train.append(jnp.mean(train_ll))
                if held_out is not None:
                    held.append(_mean_log_likelihood_jit(model, held_x, held_out.lengths))
                if bar is not None:
                    bar.update(1)
    shape = (len(num_states), len(seeds))
    stack = lambda *leaves: jnp.stack(leaves).reshape(shape + jnp.shape(leaves[0]))
    return SweepResult(
        models=jax.tree_util.tree_map(stack, *members),
        train_log_likelihood=jnp.stack(train).reshape(shape),
        held_out_log_likelihood=None if held_out is None else jnp.stack(held).reshape(shape),
        num_states=num_states,
        seeds=seeds,
    )
