"""Checkpoint templates: the exact pytree structure of what a checkpoint holds, rebuilt from its config.

``describe(obj)`` gives the metadata that identifies a model, a sweep or an EM state (kind,
config, sizes); ``template(meta)`` rebuilds its abstract pytree with ``jax.eval_shape``
(the family's own ``init_params`` on dummy data), into which ``load`` puts the stored leaves.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from cflow_jax.em.loop import EMState, em_init, initial_model
from cflow_jax.emissions.base import HMMConfig
from cflow_jax.results.capacity_selection import CapacitySelection
from cflow_jax.results.sweep_result import SweepResult
from cflow_jax.model.hmm import HMM, FitInfo
from cflow_jax.storage.codec import config_from_json, config_to_json


def _capacity_template(capacity_info, dtype):
    """The CapacitySelection shapes of a model fitted with capacity="auto" ([levels, folds] in the
    metadata, then the raced levels as [level, folds fitted, held out] where there were any)."""
    if not capacity_info:
        return None
    num_levels, num_folds, *raced = capacity_info
    return CapacitySelection(
        levels=jax.ShapeDtypeStruct((int(num_levels), 4), dtype),
        held_out=jax.ShapeDtypeStruct((int(num_levels),), dtype),
        chosen=jax.ShapeDtypeStruct((), jnp.int32),
        num_folds=int(num_folds),
        raced=tuple((int(i), int(n), float(v)) for i, n, v in (raced[0] if raced else ())),
    )


def _template_model(config: HMMConfig, num_features: int, dtype, with_info: bool, capacity_info=None, fit_key=None) -> HMM:
    k = config.num_states
    steps = 2

    def build():
        z = jnp.zeros((k, steps, num_features), dtype)
        lengths = jnp.full((k,), steps, jnp.int32)
        shift, scale = jnp.zeros(num_features, dtype), jnp.ones(num_features, dtype)
        return initial_model(config, jax.random.PRNGKey(0), z, lengths, shift, scale)

    model = jax.eval_shape(build)
    if with_info:
        model = model.replace(
            info=FitInfo(
                jax.ShapeDtypeStruct((), jnp.int32),
                jax.ShapeDtypeStruct((config.max_iters,), dtype),
                jax.ShapeDtypeStruct((), jnp.bool_),
                _capacity_template(capacity_info, dtype),
                None if fit_key is None else jax.ShapeDtypeStruct(tuple(fit_key), jnp.uint32),
            )
        )
    return model


def _template_fit_state(config: HMMConfig, num_features: int, dtype):
    model = _template_model(config, num_features, dtype, with_info=False)
    return jax.eval_shape(lambda m: em_init(m, jnp.zeros((1, 1, num_features), dtype), jax.random.PRNGKey(0)), model)


def _template_sweep(config: HMMConfig, num_features: int, dtype, num_states, seeds, held_out: bool, capacity_info=None):
    model = _template_model(config, num_features, dtype, with_info=True, capacity_info=capacity_info)
    grid = jax.ShapeDtypeStruct((len(num_states), len(seeds)), dtype)
    return SweepResult(model, grid, grid if held_out else None, tuple(num_states), tuple(seeds))


def template(meta: dict):
    """The abstract pytree (``jax.ShapeDtypeStruct`` leaves) of what a checkpoint's metadata describes."""
    config = config_from_json(meta["config"])
    d, dtype = int(meta["num_features"]), jax.dtypes.canonicalize_dtype(np.dtype(meta["dtype"]))
    kind = meta["kind"]
    if kind == "model":
        # "fit_key": the shape of the fit's key in FitInfo (checkpoints saved before it have none)
        return _template_model(config, d, dtype, bool(meta["with_info"]), meta.get("capacity_info"), meta.get("fit_key"))
    if kind == "sweep":
        return _template_sweep(config, d, dtype, meta["num_states"], meta["seeds"], bool(meta["held_out"]), meta.get("capacity_info"))
    if kind == "fit_state":
        return _template_fit_state(config, d, dtype)
    raise ValueError(f"unknown checkpoint kind {kind!r}")


def describe(obj) -> dict:
    """The metadata that identifies what obj is (kind, config, sizes)."""
    from cflow_jax.em.loop import EMState
    if isinstance(obj, HMM):
        model, meta = obj, {"kind": "model", "with_info": obj.info is not None}
    elif isinstance(obj, SweepResult):
        model = obj.models
        meta = {
            "kind": "sweep",
            "num_states": list(obj.num_states),
            "seeds": list(obj.seeds),
            "held_out": obj.held_out_log_likelihood is not None,
        }
    elif isinstance(obj, EMState):
        model, meta = obj.model, {"kind": "fit_state"}
    else:
        raise ValueError(f"cj.save stores a model (HMM) or a SweepResult; got {type(obj).__name__}")
    selection = getattr(model.info, "capacity", None)
    if selection is not None:
        meta["capacity_info"] = [int(np.shape(selection.held_out)[-1]), int(selection.num_folds)]
        if selection.raced:
            meta["capacity_info"].append([[int(i), int(n), float(v)] for i, n, v in selection.raced])
    key = getattr(model.info, "key", None)
    if key is not None and meta["kind"] == "model":
        meta["fit_key"] = list(np.shape(key))
    meta.update(
        config=config_to_json(model.config),
        num_features=int(model.shift.shape[-1]),
        dtype=str(np.asarray(model.shift).dtype),
    )
    return meta
