"""The compiled program of a hidden-state sweep, on one device or sharded over several.

Every (K, seed) member is padded to K_max states and fitted by ``vmap`` of
``em.start.initial_model`` + EM (``em.em_continue``); ``lax.while_loop`` under ``vmap`` runs
until the last member stops and freezes every member from the iteration its own criterion
holds. With a ``Mesh``, the member axis is split over a 1-D mesh (``shard_map``: each
device runs its own members' loop, no communication between iterations).

Stages: "all" (init + EM + scores, one program), or "init", "continue", "scores" for a
sweep with a progress bar (EM in chunks between which the bar advances). ``shared["rule"]``
(optional, ``em.StoppingRule``) gives the stopping rule as traced values: the program's config
then holds the defaults, so sweeps that differ only in tol, window or patience share it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from cflow_jax import inference
from cflow_jax._utils.host_arrays import to_device
from cflow_jax.em.loop import em_continue, em_init, em_result, initial_model
from cflow_jax.emissions.base import HMMConfig
from cflow_jax.model.hmm import HMM, emission_log_likes

Array = jax.Array


def _mean_log_likelihood(model: HMM, x: Array, lengths: Array) -> Array:
    log_likes = emission_log_likes(model, x)
    lm = jax.vmap(inference.log_marginal, in_axes=(None, None, 0, 0))(model.log_initial, model.log_transition, log_likes, lengths)
    return jnp.mean(lm)


mean_log_likelihood_jit = jax.jit(_mean_log_likelihood)


def _member_init(config, key, state_mask, shared):
    z, lengths, shift, scale = shared["z"], shared["lengths"], shared["shift"], shared["scale"]
    k_init, k_em = jax.random.split(key)  # as cj.fit does with key=PRNGKey(seed)
    model = initial_model(config, k_init, z, lengths, shift, scale, state_mask)
    return em_init(model, z, k_em)


def _member_scores(state, shared):
    model = em_result(state, shared.get("rule"))
    train = _mean_log_likelihood(model, shared["x"], shared["lengths"])
    held = _mean_log_likelihood(model, shared["held_x"], shared["held_lengths"]) if "held_x" in shared else None
    return model, train, held


def _program(config: HMMConfig, stage: str):
    """The per-shard function of a stage: 'all' (init + EM + scores), 'init', 'continue', 'scores'."""

    def init(members, shared):
        return jax.vmap(lambda k, m: _member_init(config, k, m, shared))(members["key"], members["state_mask"])

    def cont(states, shared, stop_at):
        return jax.vmap(lambda s: em_continue(s, shared["z"], shared["lengths"], stop_at, rule=shared.get("rule")))(states)

    def scores(states, shared):
        return jax.vmap(lambda s: _member_scores(s, shared))(states)

    if stage == "all":
        return lambda members, shared: scores(cont(init(members, shared), shared, config.max_iters), shared)
    return {"init": init, "continue": cont, "scores": scores}[stage]


_COMPILED: dict = {}


def compiled(config: HMMConfig, stage: str, mesh: Mesh | None):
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


def put(tree, sharding):
    """Places host arrays as global arrays with the given sharding (works on several hosts)."""
    if sharding is None:
        return jax.tree_util.tree_map(to_device, tree)

    def one(a):
        a = np.asarray(a)
        return jax.make_array_from_callback(a.shape, sharding, lambda index: a[index])

    return jax.tree_util.tree_map(one, tree)


def to_host(tree):
    """Brings (possibly multi-host) results to every host as numpy arrays."""
    leaves = jax.tree_util.tree_leaves(tree)
    if all(getattr(leaf, "is_fully_addressable", True) for leaf in leaves):
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)
