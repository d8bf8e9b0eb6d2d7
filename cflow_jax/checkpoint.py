"""Saving and loading models, sweeps and in-progress fits with orbax.

A checkpoint is a directory::

    path/
      cflow_jax.json   format name and version, what is stored (model / sweep / fit_state),
                       the config (class name + fields), leaf shapes and dtypes
      arrays/          the pytree's array leaves, written by orbax's PyTreeCheckpointer

``load`` needs nothing from the caller: it looks the config class up among the
registered emission families, rebuilds the config, builds an abstract model of that
config with ``jax.eval_shape`` (the family's own ``init_params`` on dummy data), and puts
the stored leaves into that structure.

Saving is atomic (``_atomic_dir``): everything is written to a temporary directory beside
``path`` and renamed into place, so a crash during a save leaves the previous checkpoint
intact (a crash between the two renames of an overwrite leaves it as ``.NAME.old-*`` beside
``path``). A killed save leaves its temporary ``.NAME.tmp-PID-*`` directory behind; the next
save of ``path`` removes those whose process is gone.

A checkpoint keeps the float dtype it was saved in; loading a float64 checkpoint while
``jax_enable_x64`` is off warns that its arrays are rounded to float32.
"""

from __future__ import annotations

import dataclasses
import json
import os
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from cflow_jax._atomic_dir import atomic_directory
from cflow_jax.emissions.base import HMMConfig
from cflow_jax.hmm import HMM, FitInfo

FORMAT = "cflow_jax-checkpoint"
VERSION = 1
META_FILE = "cflow_jax.json"
ARRAYS_DIR = "arrays"

__all__ = ["save", "load", "exists", "FORMAT", "VERSION"]


# ----------------------------------------------------------------------------------------
# Configs as JSON.


def _encode_value(value, where: str):
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, (np.integer, np.floating, np.bool_)):
        return value.item()
    if isinstance(value, (tuple, list)):
        items = [_encode_value(v, f"{where}[{i}]") for i, v in enumerate(value)]
        return {"__tuple__": items} if isinstance(value, tuple) else items
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {"__dataclass__": _class_path(type(value)), "fields": _encode_fields(value)}
    raise ValueError(f"config field {where} has a value of type {type(value).__name__} that checkpoints cannot store")


def _encode_fields(obj) -> dict:
    return {f.name: _encode_value(getattr(obj, f.name), f.name) for f in dataclasses.fields(obj)}


def _class_path(cls) -> dict:
    return {"name": cls.__qualname__, "module": cls.__module__}


def _decode_value(value):
    if isinstance(value, list):
        return [_decode_value(v) for v in value]
    if isinstance(value, dict):
        if "__tuple__" in value:
            return tuple(_decode_value(v) for v in value["__tuple__"])
        if "__dataclass__" in value:
            cls = _import_class(value["__dataclass__"])
            return cls(**{k: _decode_value(v) for k, v in value["fields"].items()})
        return {k: _decode_value(v) for k, v in value.items()}
    return value


def _import_class(path: dict):
    import importlib

    module = path.get("module", "")
    if not module.startswith("cflow_jax"):
        raise ValueError(f"the checkpoint names a class from outside cflow_jax ({module}); refusing to import it")
    obj = importlib.import_module(module)
    for part in path["name"].split("."):
        obj = getattr(obj, part)
    return obj


def config_to_json(config: HMMConfig) -> dict:
    """{"class": name, "module": module, "fields": {...}} of a config instance."""
    return {"class": type(config).__name__, "module": type(config).__module__, "fields": _encode_fields(config)}


def registered_config_classes() -> list[type]:
    """The config classes of every registered emission family."""
    from cflow_jax import emissions

    return list(emissions._REGISTRY)


def config_from_json(data: dict) -> HMMConfig:
    """The config instance of ``config_to_json``; the class is looked up among registered families."""
    name, module = data.get("class"), data.get("module")
    classes = [c for c in registered_config_classes() if c.__name__ == name]
    if len(classes) > 1:
        classes = [c for c in classes if c.__module__ == module] or classes
    if not classes:
        known = sorted(c.__name__ for c in registered_config_classes())
        raise ValueError(f"the checkpoint's model kind {name!r} is not a registered emission family (known: {known})")
    cls = classes[0]
    fields = {k: _decode_value(v) for k, v in data.get("fields", {}).items()}
    try:
        return cls(**fields)
    except TypeError as e:
        raise ValueError(f"the checkpoint's {name} fields do not fit this version of cflow_jax: {e}") from None


# ----------------------------------------------------------------------------------------
# Templates: the exact pytree structure of what a checkpoint holds, rebuilt from its config.


def _capacity_template(capacity_info, dtype):
    """The CapacitySelection shapes of a model fitted with capacity="auto" ([levels, folds] in the metadata)."""
    if not capacity_info:
        return None
    from cflow_jax.capacity import CapacitySelection

    num_levels, num_folds = (int(v) for v in capacity_info)
    return CapacitySelection(
        levels=jax.ShapeDtypeStruct((num_levels, 4), dtype),
        held_out=jax.ShapeDtypeStruct((num_levels,), dtype),
        chosen=jax.ShapeDtypeStruct((), jnp.int32),
        num_folds=num_folds,
    )


def _template_model(config: HMMConfig, num_features: int, dtype, with_info: bool, capacity_info=None) -> HMM:
    from cflow_jax.em import initial_model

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
            )
        )
    return model


def _template_fit_state(config: HMMConfig, num_features: int, dtype):
    from cflow_jax.em import em_init

    model = _template_model(config, num_features, dtype, with_info=False)
    return jax.eval_shape(lambda m: em_init(m, jnp.zeros((1, 1, num_features), dtype), jax.random.PRNGKey(0)), model)


def _template_sweep(config: HMMConfig, num_features: int, dtype, num_states, seeds, held_out: bool, capacity_info=None):
    from cflow_jax.sweep import SweepResult

    model = _template_model(config, num_features, dtype, with_info=True, capacity_info=capacity_info)
    grid = jax.ShapeDtypeStruct((len(num_states), len(seeds)), dtype)
    return SweepResult(model, grid, grid if held_out else None, tuple(num_states), tuple(seeds))


def _template(meta: dict):
    config = config_from_json(meta["config"])
    d, dtype = int(meta["num_features"]), jax.dtypes.canonicalize_dtype(np.dtype(meta["dtype"]))
    kind = meta["kind"]
    if kind == "model":
        return _template_model(config, d, dtype, bool(meta["with_info"]), meta.get("capacity_info"))
    if kind == "sweep":
        return _template_sweep(config, d, dtype, meta["num_states"], meta["seeds"], bool(meta["held_out"]), meta.get("capacity_info"))
    if kind == "fit_state":
        return _template_fit_state(config, d, dtype)
    raise ValueError(f"unknown checkpoint kind {kind!r}")


def _describe(obj) -> dict:
    """The metadata that identifies what obj is (kind, config, sizes)."""
    from cflow_jax.em import EMState
    from cflow_jax.sweep import SweepResult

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
    meta.update(
        config=config_to_json(model.config),
        num_features=int(model.shift.shape[-1]),
        dtype=str(np.asarray(model.shift).dtype),
    )
    return meta


# ----------------------------------------------------------------------------------------
# Writing and reading.


def _write_arrays(directory: Path, arrays: dict) -> None:
    """Writes a flat dict of numpy arrays with orbax (a synchronous PyTreeCheckpointer)."""
    import orbax.checkpoint as ocp

    ocp.PyTreeCheckpointer().save(os.fspath(directory), arrays)


def _read_arrays(directory: Path, names) -> dict:
    import orbax.checkpoint as ocp

    restore_args = {name: ocp.RestoreArgs(restore_type=np.ndarray) for name in names}
    return ocp.PyTreeCheckpointer().restore(os.fspath(directory), args=ocp.args.PyTreeRestore(restore_args=restore_args))


def _is_key_array(leaf) -> bool:
    return isinstance(leaf, jax.Array) and jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key)


def _flatten(obj) -> tuple[dict, list[dict], object]:
    leaves, treedef = jax.tree_util.tree_flatten(obj)
    paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(obj)[0]]
    arrays, info = {}, []
    for i, (leaf, where) in enumerate(zip(leaves, paths)):
        entry = {"path": where}
        if _is_key_array(leaf):
            entry["prng_impl"] = str(jax.random.key_impl(leaf))
            leaf = jax.random.key_data(leaf)
        a = np.asarray(leaf)
        entry.update(shape=list(a.shape), dtype=str(a.dtype))
        if a.size:
            arrays[f"leaf_{i:05d}"] = a
        info.append(entry)
    return arrays, info, treedef


def _checkpoint_meta(path: Path) -> dict:
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}")
    if not path.is_dir():
        raise ValueError(f"{path} is a file, not a cflow_jax checkpoint directory")
    meta_file = path / META_FILE
    if not meta_file.exists():
        raise ValueError(f"{path} is not a cflow_jax checkpoint (no {META_FILE}); was it written by cj.save?")
    try:
        meta = json.loads(meta_file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"the checkpoint at {path} is corrupt: {META_FILE} is not valid JSON ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ValueError(f"{path} is not a cflow_jax checkpoint ({META_FILE} does not name the format {FORMAT!r})")
    if not isinstance(meta.get("version"), int) or meta["version"] > VERSION:
        raise ValueError(f"the checkpoint at {path} has format version {meta.get('version')}; this cflow_jax reads up to {VERSION}: upgrade cflow_jax")
    for field in ("kind", "config", "num_features", "dtype", "leaves"):
        if field not in meta:
            raise ValueError(f"the checkpoint at {path} is corrupt: {META_FILE} lacks {field!r}")
    return meta


def exists(path) -> bool:
    """Whether ``path`` holds a cflow_jax checkpoint (of any kind)."""
    path = Path(path)
    return path.is_dir() and (path / META_FILE).is_file()


def save(obj, path, overwrite: bool = False, *, _extra: dict | None = None) -> Path:
    """Saves a model (any kind), a SweepResult or a monitor to the directory ``path``, atomically.

    An existing checkpoint at ``path`` is replaced only with ``overwrite=True`` (otherwise
    FileExistsError); a directory that is not a cflow_jax checkpoint is never replaced.
    Returns the path.
    """
    from cflow_jax import monitor_checkpoint

    if monitor_checkpoint.is_monitor(obj):
        return monitor_checkpoint.save_monitor(obj, path, overwrite)
    path = Path(os.path.abspath(os.fspath(path)))
    meta = _describe(obj)
    if _extra:
        meta.update(_extra)
    if path.exists():
        if not overwrite:
            raise FileExistsError(f"{path} already exists: pass overwrite=True to replace it")
        if not path.is_dir() or (any(path.iterdir()) and not exists(path)):
            raise ValueError(f"{path} exists and is not a cflow_jax checkpoint: refusing to replace it; choose another path")
    arrays, leaves, treedef = _flatten(obj)
    template_def = jax.tree_util.tree_structure(_template(meta))
    if template_def != treedef:
        raise ValueError(
            f"this {type(obj).__name__} does not have the structure its config ({meta['config']['class']}) rebuilds, "
            "so it could not be loaded: was it assembled by hand?"
        )
    meta = {"format": FORMAT, "version": VERSION, **meta, "leaves": leaves}

    with atomic_directory(path) as tmp:
        if arrays:
            _write_arrays(tmp / ARRAYS_DIR, arrays)
        with open(tmp / META_FILE, "w") as f:  # written last: its presence marks a complete checkpoint
            json.dump(meta, f, indent=1)
            f.flush()
            os.fsync(f.fileno())
    return path


def _warn_if_downcast(path: Path, meta: dict) -> None:
    stored = np.dtype(meta["dtype"])
    loaded = jax.dtypes.canonicalize_dtype(stored)
    if loaded != stored:
        warnings.warn(
            f"the checkpoint at {path} was saved in {stored} but jax_enable_x64 is off: its arrays are loaded as "
            f"{loaded} (rounded). Call jax.config.update('jax_enable_x64', True) before cj.load to keep {stored}.",
            UserWarning,
            stacklevel=4,
        )


def _load(path) -> tuple[object, dict]:
    path = Path(os.path.abspath(os.fspath(path)))
    meta = _checkpoint_meta(path)
    _warn_if_downcast(path, meta)
    template = _template(meta)
    template_leaves, treedef = jax.tree_util.tree_flatten(template)
    leaves = meta["leaves"]
    if len(leaves) != len(template_leaves):
        raise ValueError(
            f"the checkpoint at {path} holds {len(leaves)} arrays but its {meta['config']['class']} needs {len(template_leaves)}: "
            "it is corrupt or from an incompatible version"
        )
    names = [f"leaf_{i:05d}" for i, e in enumerate(leaves) if int(np.prod(e["shape"]))]
    if names:
        if not (path / ARRAYS_DIR).is_dir():
            raise ValueError(f"the checkpoint at {path} is truncated: its {ARRAYS_DIR}/ directory is missing")
        try:
            stored = _read_arrays(path / ARRAYS_DIR, names)
        except Exception as e:  # orbax / tensorstore errors of many kinds
            raise ValueError(f"the checkpoint at {path} is truncated or corrupt: its arrays cannot be read ({type(e).__name__}: {e})") from None
    else:
        stored = {}
    out = []
    for i, (entry, want) in enumerate(zip(leaves, template_leaves)):
        name = f"leaf_{i:05d}"
        shape = tuple(entry["shape"])
        a = np.asarray(stored[name]) if name in stored else np.zeros(shape, entry["dtype"])
        if name in names and name not in stored:
            raise ValueError(f"the checkpoint at {path} is truncated: array {entry['path']} is missing")
        if a.shape != shape or str(a.dtype) != entry["dtype"]:
            raise ValueError(f"the checkpoint at {path} is corrupt: array {entry['path']} has shape {a.shape} {a.dtype}, expected {shape} {entry['dtype']}")
        want_shape = tuple(want.shape)
        # Sweep leaves carry two leading grid axes beyond the single-model template.
        if meta["kind"] == "sweep" and entry["path"].startswith(".models"):
            want_shape = (len(meta["num_states"]), len(meta["seeds"])) + want_shape
        if "prng_impl" not in entry and a.shape != want_shape:
            raise ValueError(f"the checkpoint at {path} is corrupt: array {entry['path']} has shape {a.shape}, its config needs {want_shape}")
        leaf = jnp.asarray(a)
        if "prng_impl" in entry:
            leaf = jax.random.wrap_key_data(leaf, impl=entry["prng_impl"])
        out.append(leaf)
    return jax.tree_util.tree_unflatten(treedef, out), meta


def load(path):
    """Loads what ``save`` wrote: a model (HMM) or a SweepResult (or a fit's EMState).

    Raises FileNotFoundError if nothing is at ``path`` and ValueError for a directory that
    is not a cflow_jax checkpoint, is truncated or corrupt, or names an unknown model kind.
    A monitor (``cj.fit_monitor``) loads with its models.
    """
    from cflow_jax import monitor_checkpoint

    if monitor_checkpoint.is_monitor_checkpoint(path):
        return monitor_checkpoint.load_monitor(path)
    return _load(path)[0]


def save_fit_state(state, path, fingerprint: str) -> None:
    """Saves the EM carry of a fit in progress (replacing the previous one)."""
    save(state, path, overwrite=True, _extra={"data_fingerprint": fingerprint})


def load_fit_state(path, config: HMMConfig, fingerprint: str):
    """The EMState saved at path by a fit of ``config`` on the same data, or a clear ValueError."""
    state, meta = _load(path)
    if meta["kind"] != "fit_state":
        raise ValueError(f"{path} holds a {meta['kind']}, not the state of a fit in progress: choose another checkpoint_path")
    if state.model.config != config:
        raise ValueError(f"the fit saved at {path} used {state.model.config}, not {config}: resume with the same config")
    if meta.get("data_fingerprint") != fingerprint:
        raise ValueError(f"the fit saved at {path} was run on other data (or another freeze): resume with the same demos")
    return state
