"""The checkpoint codec: configs as JSON and pytrees as flat, named numpy arrays.

A config is stored as {"class", "module", "fields"} (nested dataclasses and tuples
tagged); it is rebuilt only from the classes of the registered emission families. A
pytree is stored as its leaves ``leaf_00000, ...`` (typed PRNG keys as their key data and
implementation name) plus a list of {path, shape, dtype} entries in the metadata.
"""

from __future__ import annotations

import dataclasses
import importlib

import jax
import jax.numpy as jnp
import numpy as np

from cflow_jax import emissions
from cflow_jax.emissions.base import HMMConfig

FORMAT = "cflow_jax-checkpoint"
VERSION = 1
META_FILE = "cflow_jax.json"
ARRAYS_DIR = "arrays"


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


def is_key_array(leaf) -> bool:
    return isinstance(leaf, jax.Array) and jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key)


def flatten(obj) -> tuple[dict, list[dict], object]:
    """(arrays {leaf_NNNNN: ndarray} of the non-empty leaves, leaf entries [{path, shape, dtype}], treedef)."""
    leaves, treedef = jax.tree_util.tree_flatten(obj)
    paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(obj)[0]]
    arrays, info = {}, []
    for i, (leaf, where) in enumerate(zip(leaves, paths)):
        entry = {"path": where}
        if is_key_array(leaf):
            entry["prng_impl"] = str(jax.random.key_impl(leaf))
            leaf = jax.random.key_data(leaf)
        a = np.asarray(leaf)
        entry.update(shape=list(a.shape), dtype=str(a.dtype))
        if a.size:
            arrays[f"leaf_{i:05d}"] = a
        info.append(entry)
    return arrays, info, treedef
