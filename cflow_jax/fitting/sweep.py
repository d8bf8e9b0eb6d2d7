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

Flow sweeps on CPU run the same compiled program one member per call instead
(``strategy="loop"``), the calls side by side on the CPU's cores: a batch of flows costs the
sum of its members on CPU and waits for the slowest, while one member per call stops on its
own criterion; the program is still compiled once (K_max slots, masked), where fitting the
members with ``cj.fit`` compiles one program per K.
"""

from __future__ import annotations

import math
import warnings
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from cflow_jax._utils.host_arrays import to_device
from cflow_jax._utils.memory_maps import release_if_crowded
from cflow_jax._utils.progress import progress_bar
from cflow_jax._utils.side_by_side import map_side_by_side
from cflow_jax.data.demos import Demos
from cflow_jax.data.validation import as_demos, check_feature_dim, check_num_states, demo_groups, warn_states_beyond_keyframes
from cflow_jax.em.loop import _standardized, em_done, fit_standardizer, stopping_program
from cflow_jax.emissions.base import HMMConfig
from cflow_jax.emissions.gaussian import GaussianHMMConfig
from cflow_jax.fitting import capacity
from cflow_jax.fitting.sweep_program import compiled, mean_log_likelihood_jit, put, to_host
from cflow_jax.results.sweep_result import SweepResult, pad_states, select_states  # noqa: F401 (re-exported)

__all__ = ["SweepResult", "sweep", "select_states"]


def warn_identical_seeds(config: HMMConfig, seeds) -> None:
    """Warns when several seeds cannot give different members (a Gaussian HMM's segments start uses no key)."""
    if isinstance(config, GaussianHMMConfig) and config.init == "segments" and len(seeds) > 1:
        warnings.warn(
            f"the {len(seeds)} seeds give identical Gaussian HMMs: init='segments' does not use the key and the "
            "Gaussian M-step is deterministic. Use init='kmeans' for members that differ, or seeds=[0]",
            UserWarning,
            stacklevel=3,
        )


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
    strategy: str | None = None,
) -> SweepResult:
    """Fits one model per (K, seed) pair by one compiled program (vmapped over the members, or run one member at a time).

    cfg: the model kind and its EM settings (its num_states is ignored).
    demos: training Demos or a list of (T_i, D) arrays; the standardisation is fitted on
        them once and shared by every member.
    num_states, seeds: the grid. Member (K, seed) equals
        ``cj.fit(cfg.replace(num_states=K), demos, key=jax.random.PRNGKey(seed))``.
    held_out: optional Demos scored by every member (``held_out_log_likelihood``).
    devices: e.g. ``jax.devices()``: the members are split over these devices (a 1-D mesh,
        member count padded to a multiple of the device count). None: the default device.
    progress: a progress bar (EM runs in chunks between which the bar advances).
    groups: (R,) demonstration id of every sequence (default ``demos.ids``), accepted for
        every kind as by ``cj.fit``: with capacity="auto" (flow configs) every member
        chooses its capacity as ``cj.fit`` does (``cflow_jax.fitting.capacity``): the search of its own
        K, the Ks side by side (a level's fold members batched on accelerators; devices and
        strategy unused); the other kinds do not use it.
    strategy: "vmap" (all members as one batched program) or "loop" (the same program, one
        member per call, calls side by side on the CPU's cores); default ``default_strategy(cfg, devices)``: "loop" for flow
        kinds on CPU without devices, else "vmap". Both give the same members.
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
    groups = demo_groups(groups, demos)
    warn_states_beyond_keyframes(max(num_states), demos)
    strategy = default_strategy(cfg, devices) if strategy is None else strategy
    if strategy not in ("vmap", "loop"):
        raise ValueError(f"strategy must be 'vmap' or 'loop'; got {strategy!r}")
    if strategy == "loop" and devices is not None:
        raise ValueError("strategy='loop' runs on the default device; pass devices=None or strategy='vmap'")
    release_if_crowded()
    k_max = max(num_states)
    config = cfg.replace(num_states=k_max)
    if cfg.chooses_capacity:
        return _auto_capacity_sweep(config, demos, num_states, seeds, held_out, groups, progress)

    shift, scale = fit_standardizer(demos)
    x = jnp.asarray(demos.x)
    shared = {
        "z": _standardized(x, shift, scale, demos.mask),
        "lengths": demos.lengths,
        "shift": shift,
        "scale": scale,
        "x": x,
    }
    program_config, shared["rule"] = stopping_program(config, x.dtype)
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
    members = put(members, member_sharding)
    shared = put(jax.device_get(shared), shared_sharding)

    if strategy == "loop":
        model, train, held = _one_member_per_call(program_config, members, shared, count, progress)
    elif not progress:
        model, train, held = compiled(program_config, "all", mesh)(members, shared)
    else:
        chunk = max(1, math.ceil(config.max_iters / 20))
        with progress_bar(config.max_iters, desc=f"sweep {type(cfg).__name__} x{count}") as bar:
            states = compiled(program_config, "init", mesh)(members, shared)
            cont = compiled(program_config, "continue", mesh)
            done_iters = 0
            while True:
                it = np.asarray(to_host(states.iteration))[:count]
                finished = np.asarray(to_host(em_done(states, config, shared["rule"])))[:count]
                bar.update(int(it.max()) - done_iters)
                done_iters = int(it.max())
                bar.set_postfix(running=int((~finished).sum()))
                if finished.all():
                    break
                stop_at = put(np.asarray(done_iters + chunk, np.int32), shared_sharding)
                states = cont(states, shared, stop_at)
            model, train, held = compiled(program_config, "scores", mesh)(states, shared)

    model, train, held = to_host((model.replace(config=config), train, held))
    shape = (len(num_states), len(seeds))

    def grid(leaf):
        leaf = np.asarray(leaf)[:count]
        return to_device(leaf.reshape(shape + leaf.shape[1:]))

    return SweepResult(
        models=jax.tree_util.tree_map(grid, model),
        train_log_likelihood=grid(train),
        held_out_log_likelihood=None if held is None else grid(held),
        num_states=num_states,
        seeds=seeds,
    )


def default_strategy(cfg: HMMConfig, devices=None) -> str:
    """"loop" for flow kinds on CPU without devices (measured on 2 cores: 14 C-FlowHMMs, K = 3..9
    x 2 seeds, 18 s against 43 s batched and 51 s with cj.fit one by one), else "vmap"."""
    flow = not isinstance(cfg, GaussianHMMConfig)
    return "loop" if flow and devices is None and jax.default_backend() == "cpu" else "vmap"


def _one_member_per_call(config: HMMConfig, members: dict, shared: dict, count: int, progress: bool):
    """The "all" program run on one member per call, calls side by side on the CPU's cores
    (``map_side_by_side``); results stacked as the batched program returns them."""
    fn = compiled(config, "all", None)
    with progress_bar(count, enabled=progress, desc=f"sweep {type(config).__name__} x{count}") as bar:
        outs = map_side_by_side(lambda i: to_host(fn({k: v[i : i + 1] for k, v in members.items()}, shared)), range(count),
                                on_result=None if bar is None else (lambda _: bar.update(1)))
    return jax.tree_util.tree_map(lambda *leaves: np.concatenate(leaves), *outs)


def _auto_capacity_sweep(config: HMMConfig, demos: Demos, num_states, seeds, held_out, groups, progress: bool) -> SweepResult:
    """Every (K, seed) member chooses its capacity on held-out demos as ``cj.fit`` does: the
    search of ``cj.fit(config.replace(num_states=K))`` (exactly K state slots: on CPU a flow's
    run time grows with its slots, and a K = 3 member padded to 9 slots took 3x as long), the
    model then padded to K_max. The Ks run side by side, each K's seeds one after another (its
    program is compiled once)."""
    shared = capacity.shared_data(demos)
    folds = capacity.demo_folds(len(demos), groups, config.capacity_folds)
    demo_of = capacity.demo_index(len(demos), groups)
    if held_out is not None:
        held_out = as_demos(held_out)
        check_feature_dim(demos.num_features, held_out)
        held_x = jnp.asarray(held_out.x, shared["x"].dtype)

    def members_of(k):
        out = []
        for seed in seeds:
            model, train_ll = capacity.search(config.replace(num_states=k), demos, jax.random.PRNGKey(int(seed)), np.ones(k, bool), folds,
                                              shared=shared, keep_fold_fits=False, demo_of=demo_of)  # members keep no fold fits
            # nor which levels were raced out (a static field: members stack only if theirs are alike)
            model = model.replace(info=model.info.replace(capacity=model.info.capacity.replace(raced=())))
            held = None if held_out is None else mean_log_likelihood_jit(model, held_x, held_out.lengths)
            out.append(jax.device_get((pad_states(model, config.num_states).replace(config=config), jnp.mean(train_ll), held)))
            if bar is not None:
                bar.update(1)
        return out

    with progress_bar(len(num_states) * len(seeds), enabled=progress, desc=f"sweep {type(config).__name__} (capacity auto)") as bar:
        # Every K compiles a program of its own: no call needs to run alone first.
        members = [m for per_k in map_side_by_side(members_of, num_states, first_alone=False) for m in per_k]
    models, train, held = zip(*members)
    shape = (len(num_states), len(seeds))
    stack = lambda *leaves: jnp.stack(leaves).reshape(shape + jnp.shape(leaves[0]))
    return SweepResult(
        models=jax.tree_util.tree_map(stack, *models),
        train_log_likelihood=jnp.stack(train).reshape(shape),
        held_out_log_likelihood=None if held_out is None else jnp.stack(held).reshape(shape),
        num_states=num_states,
        seeds=seeds,
    )
