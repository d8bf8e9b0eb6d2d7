"""Demonstration data: the Demos container, file formats, PCA, LASA and toy datasets.

Names load on first use, so that ``cflow_jax.data.demo_files`` (numpy only) can be imported
without jax.
"""

import importlib

_NAMES = {
    "Demos": "cflow_jax.data.demos",
    "DemoTable": "cflow_jax.data.io",
    "load_csv": "cflow_jax.data.io",
    "load_labelled": "cflow_jax.data.io",
    "load_npz": "cflow_jax.data.io",
    "read_demos": "cflow_jax.data.io",
    "save_csv": "cflow_jax.data.io",
    "save_npz": "cflow_jax.data.io",
    "LASA_SHAPES": "cflow_jax.data.lasa",
    "NEAR_MISS_FAMILIES": "cflow_jax.data.lasa",
    "LasaKeyframes": "cflow_jax.data.lasa",
    "lasa_keyframes": "cflow_jax.data.lasa",
    "lasa_time_steps": "cflow_jax.data.lasa",
    "load_lasa_trajectories": "cflow_jax.data.lasa",
    "split_by_demo": "cflow_jax.data.lasa",
    "train_test_split": "cflow_jax.data.lasa",
    "PCA": "cflow_jax.data.pca",
    "TOY_GAP_REGION": "cflow_jax.data.toy",
    "gap_fraction": "cflow_jax.data.toy",
    "toy_clusters": "cflow_jax.data.toy",
}

__all__ = sorted(_NAMES)


def __getattr__(name: str):
    if name not in _NAMES:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(_NAMES[name]), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
