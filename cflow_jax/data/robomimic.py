"""Demonstrations from a robomimic HDF5 file, read with h5py (``pip install 'cflow_jax[hdf5]'``).

The layout::

    data/demo_0/obs/<key>     (T, d) arrays: robot0_eef_pos, robot0_joint_pos, object, ...
    data/demo_0/actions       (T, A); also rewards, dones, states; attribute num_samples = T
    mask/<name>               demo names as bytes: train, valid (splits), and others such as
                              better / okay / worse (the multi-human sets' operators)

One ``demo_N`` group is one demonstration, id its name; demos come in N order. ``split``
names a mask: only its demos are read. Labels come from the masks ``success`` / ``successful``
(label 1) and ``failure`` / ``fail`` / ``failed`` (label 0) where the file has either: the
demos of a success mask are 1 and the others 0, or those of a failure mask 0 and the others
1; other masks (train, valid, better, ...) give no labels. ``labels=`` overrides them.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from cflow_jax.data.robot_files import finish, require

__all__ = ["load_robomimic"]

DEFAULT_OBS_KEYS = ("robot0_eef_pos",)
DEMO_LEVEL_KEYS = ("actions", "rewards", "dones", "states")
SUCCESS_MASKS = ("success", "successful")
FAILURE_MASKS = ("failure", "fail", "failed")


def _demo_number(name: str) -> tuple:
    match = re.search(r"(\d+)$", name)
    return (int(match.group(1)) if match else -1, name)


def _mask(file, name: str) -> list[str]:
    return [v.decode() if isinstance(v, bytes) else str(v) for v in np.asarray(file["mask"][name]).reshape(-1)]


def _mask_labels(file, names: list[str]):
    masks = set(file["mask"].keys()) if "mask" in file else set()
    for candidates, inside in ((SUCCESS_MASKS, 1), (FAILURE_MASKS, 0)):
        for mask in candidates:
            if mask in masks:
                members = set(_mask(file, mask))
                return [inside if n in members else 1 - inside for n in names]
    return None


def _values(group, key: str, path, demo: str) -> np.ndarray:
    obs = group["obs"] if "obs" in group else {}
    if key in obs:
        data = obs[key]
    elif key in DEMO_LEVEL_KEYS and key in group:
        data = group[key]
    else:
        keys = sorted(obs.keys()) if hasattr(obs, "keys") else []
        raise ValueError(f"{path}: {demo} has no observation {key!r}; its obs keys are {keys}, and "
                         f"{[k for k in DEMO_LEVEL_KEYS if k in group]} at the demo level")
    values = np.asarray(data, dtype=np.float64)
    return values.reshape(len(values), -1)


def load_robomimic(path, obs_keys=DEFAULT_OBS_KEYS, keyframes=None, split: str | None = None, labels=None,
                   labelled: bool = False):
    """Demonstrations from a robomimic HDF5 file (module docstring), as ``cj.load_csv`` returns them.

    path: the .hdf5 file. obs_keys: the observations that become the D features, in order
        (each (T, d) array gives d; "actions", "rewards", ... name the demo-level arrays);
        default the end effector's position. keyframes: None keeps every step; a method name
        or a dict of ``cj.keyframes`` arguments keyframes each demo (time: the step index).
    split: a mask name ("train", "valid", ...): only its demos. labels: None (the success /
        failure masks where present, else no labels), a dict {demo name: label} or a CSV file
        (demo_id,label). labelled: return ``cj.load_labelled``'s LasaKeyframes instead.
    Returns (Demos with ids, demo_ids (R,) str demo names, labels (R,) int or None).
    """
    h5py = require("h5py", "hdf5", "h5py")
    obs_keys = (obs_keys,) if isinstance(obs_keys, str) else tuple(obs_keys)
    if not obs_keys:
        raise ValueError("obs_keys is empty: name at least one observation")
    if not Path(path).is_file():
        raise FileNotFoundError(f"no such robomimic file: {path}")
    with h5py.File(path, "r") as file:
        if "data" not in file:
            raise ValueError(f"{path} is not a robomimic file: it has no data group (groups: {sorted(file.keys())})")
        names = sorted(file["data"].keys(), key=_demo_number)
        if split is not None:
            masks = sorted(file["mask"].keys()) if "mask" in file else []
            if split not in masks:
                raise ValueError(f"{path} has no mask {split!r}; its masks are {masks}")
            chosen = set(_mask(file, split))
            names = [n for n in names if n in chosen]
        sequences = [np.concatenate([_values(file["data"][n], k, path, n) for k in obs_keys], axis=1) for n in names]
        if labels is None:
            labels = _mask_labels(file, names)
    times = [np.arange(len(s), dtype=np.float64) for s in sequences]
    return finish(sequences, names, times, keyframes, labels, source=str(path), labelled=labelled,
                  dataset_name=Path(path).stem)
