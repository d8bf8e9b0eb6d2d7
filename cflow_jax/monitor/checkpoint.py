"""Saving and loading monitors (``cj.save(monitor, path)``, ``cj.load(path)``).

A monitor checkpoint is a directory::

    path/
      cflow_jax.json   format, kind "monitor" or "kfree_monitor", the monitor's settings
      rule.npz         the linear rule (with its clip bounds; a monitor saved before they existed
                       loads without them and decides unclipped), calibration, alarm level,
                       progress expectations, goal Gaussians and DTW references, the anchor,
                       fit info
      model/           its model, a model checkpoint (``cj.save``)
      fold_0/ ...      its fold models, when it predicts with them
      member_K/ ...    (K-free monitor) one monitor checkpoint per K

Written to a temporary directory beside ``path`` and renamed into place, like every checkpoint.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from cflow_jax.storage import io as checkpoint_io
from cflow_jax.storage.codec import FORMAT, META_FILE, VERSION
from cflow_jax._utils.atomic_dir import atomic_directory
from cflow_jax._utils.host_arrays import to_device
from cflow_jax.monitor.fitted import Monitor, MonitorFitInfo
from cflow_jax.monitor.kfree import KFreeMonitor
from cflow_jax.monitor.anchor import SuccessAnchor
from cflow_jax.monitor.dtw import SequenceBank
from cflow_jax.monitor.features import GoalModel, ProgressModel, Reference, num_columns

__all__ = ["is_monitor", "is_monitor_checkpoint", "load_monitor", "save_monitor"]

KINDS = ("monitor", "kfree_monitor")
_BANKS = ("successes", "failures")  # a Reference's DTW references
_BANK_FIELDS = ("x", "lengths", "valid", "shift", "scale")
_RULE = ("weights", "bias", "feature_mean", "feature_scale", "feature_low", "feature_high", "calibration", "alarm_level",
         "proba_slope", "proba_intercept")


def is_monitor(obj) -> bool:
    return isinstance(obj, (Monitor, KFreeMonitor))


def _meta(path: Path) -> dict | None:
    try:
        meta = json.loads((path / META_FILE).read_text())
    except (OSError, ValueError):
        return None
    return meta if isinstance(meta, dict) and meta.get("kind") in KINDS else None


def is_monitor_checkpoint(path) -> bool:
    return _meta(Path(os.fspath(path))) is not None


def _write(mon: Monitor, directory: Path) -> dict:
    if mon.model is None:
        raise ValueError("this monitor holds no model (fitted from features): fit it with cj.fit_monitor to save it")
    arrays = {name: np.asarray(getattr(mon, name)) for name in _RULE if getattr(mon, name) is not None}
    references = [mon.reference] + list(mon.fold_reference or ())
    for i, ref in enumerate(references):
        if ref is not None and ref.progress is not None:
            arrays[f"progress_{i}_mean"], arrays[f"progress_{i}_spread"] = np.asarray(ref.progress.mean), np.asarray(ref.progress.spread)
        if ref is not None and ref.goal is not None:
            arrays[f"goal_{i}_mean"], arrays[f"goal_{i}_scale_tril"] = np.asarray(ref.goal.mean), np.asarray(ref.goal.scale_tril)
        if ref is not None and ref.negative is not None:
            checkpoint_io.save_tree(ref.negative, directory / f"negative_{i}")
        for bank in _BANKS:
            if ref is not None and getattr(ref, bank) is not None:
                arrays.update({f"{bank}_{i}_{field}": np.asarray(getattr(getattr(ref, bank), field)) for field in _BANK_FIELDS})
    meta = {"kind": "monitor", "classifier": mon.kind, "feature_set": mon.feature_set, "computed": mon.computed, "predict_with": mon.predict_with,
            "num_folds": len(mon.fold_models or ()), "info": None, "alarm_columns": list(mon.alarm_columns), "anchor": None}
    if mon.anchor is not None:
        arrays.update({f"anchor_{name}": np.asarray(getattr(mon.anchor, name)) for name in ("shift", "mean", "spread")})
        meta["anchor"] = {"count": mon.anchor.count, "alpha": mon.anchor.alpha}
    if mon.info is not None:
        for name in ("features", "labels", "folds"):
            arrays[f"info_{name}"] = np.asarray(getattr(mon.info, name))
        meta["info"] = {"num_refits": mon.info.num_refits, "train_macro_f1": mon.info.train_macro_f1,
                        "feature_scores": mon.info.feature_scores}
    np.savez(directory / "rule.npz", **arrays)
    checkpoint_io.save_tree(mon.model, directory / "model")
    for i, m in enumerate(mon.fold_models or ()):
        checkpoint_io.save_tree(m, directory / f"fold_{i}")
    return meta


def _scores(stored):
    return None if stored is None else {name: tuple(v) for name, v in stored.items()}


def _read(directory: Path, meta: dict) -> Monitor:
    with np.load(directory / "rule.npz") as f:
        arrays = {k: to_device(f[k]) for k in f.files}

    def reference(i):
        progress = goal = None
        if f"progress_{i}_mean" in arrays:
            progress = ProgressModel(arrays[f"progress_{i}_mean"], arrays[f"progress_{i}_spread"])
        if f"goal_{i}_mean" in arrays:
            goal = GoalModel(arrays[f"goal_{i}_mean"], arrays[f"goal_{i}_scale_tril"])
        negative = checkpoint_io.load_tree(directory / f"negative_{i}") if (directory / f"negative_{i}").exists() else None
        banks = {bank: SequenceBank(**{field: arrays[f"{bank}_{i}_{field}"] for field in _BANK_FIELDS})
                 for bank in _BANKS if f"{bank}_{i}_x" in arrays}
        if progress is None and goal is None and negative is None and not banks:
            return None
        return Reference(progress=progress, goal=goal, negative=negative, **banks)

    model = checkpoint_io.load_tree(directory / "model")
    width = num_columns(meta["feature_set"], model.num_features)  # the rule's width: the chosen set's
    if arrays["weights"].shape[0] != width:  # "all" had 6 columns before it held the goal by coordinate
        raise ValueError(
            f"{directory}: the monitor's rule has {arrays['weights'].shape[0]} weights but its feature set "
            f"{meta['feature_set']!r} has {width} columns in this version: fit the monitor again"
        )
    folds = tuple(checkpoint_io.load_tree(directory / f"fold_{i}") for i in range(meta["num_folds"])) or None
    info = None
    if meta["info"] is not None:
        info = MonitorFitInfo(arrays["info_features"], arrays["info_labels"], arrays["info_folds"],
                              num_refits=meta["info"]["num_refits"], train_macro_f1=meta["info"]["train_macro_f1"],
                              feature_scores=_scores(meta["info"].get("feature_scores")))
    rule = {name: arrays.get(name) for name in _RULE}
    alarm_columns = tuple(meta.get("alarm_columns", ()))
    if "alarm_columns" not in meta and rule["alarm_level"] is not None:  # saved when the one alarm watched the progress deviation
        alarm_columns, rule["alarm_level"] = ("progress_deviation",), rule["alarm_level"].reshape(1)
    anchor = None
    if meta.get("anchor") is not None:
        anchor = SuccessAnchor(shift=arrays["anchor_shift"], mean=arrays["anchor_mean"], spread=arrays["anchor_spread"], **meta["anchor"])
    return Monitor(
        kind=meta["classifier"], **rule, alarm_columns=alarm_columns, info=info, anchor=anchor, computed=meta.get("computed"),
        feature_set=meta["feature_set"], model=model, reference=reference(0),
        fold_models=folds, fold_reference=None if folds is None else tuple(reference(i + 1) for i in range(len(folds))),
        predict_with=meta["predict_with"],
    )


def _write_any(obj, directory: Path) -> dict:
    directory.mkdir(exist_ok=True)
    if isinstance(obj, Monitor):
        meta = _write(obj, directory)
    else:
        for k, member in zip(obj.num_states, obj.members):
            _write_any(member, directory / f"member_{k}")
        meta = {"kind": "kfree_monitor", "num_states": list(obj.num_states), "combine": obj.combine,
                "chosen": obj.chosen, "train_macro_f1": list(obj.train_macro_f1)}
    meta = {"format": FORMAT, "version": VERSION, **meta}
    (directory / META_FILE).write_text(json.dumps(meta, indent=1))  # last: marks it complete
    return meta


def save_monitor(obj, path, overwrite: bool = False) -> Path:
    """Saves a Monitor or KFreeMonitor with its models to the directory ``path``, atomically."""
    path = Path(os.path.abspath(os.fspath(path)))
    if path.exists():
        if not overwrite:
            raise FileExistsError(f"{path} already exists: pass overwrite=True to replace it")
        if not checkpoint_io.exists(path):
            raise ValueError(f"{path} exists and is not a cflow_jax checkpoint: refusing to replace it; choose another path")
    with atomic_directory(path) as tmp:
        _write_any(obj, tmp)
    return path


def load_monitor(path):
    """Loads what ``save_monitor`` wrote: a Monitor or a KFreeMonitor, models included."""
    path = Path(os.path.abspath(os.fspath(path)))
    meta = _meta(path)
    if meta is None:
        raise ValueError(f"{path} is not a cflow_jax monitor checkpoint")
    if meta.get("version", 0) > VERSION:
        raise ValueError(f"the checkpoint at {path} has format version {meta.get('version')}; upgrade cflow_jax")
    if meta["kind"] == "monitor":
        return _read(path, meta)
    members = tuple(load_monitor(path / f"member_{k}") for k in meta["num_states"])
    return KFreeMonitor(members=members, num_states=tuple(meta["num_states"]), combine=meta["combine"],
                        chosen=meta["chosen"], train_macro_f1=tuple(meta["train_macro_f1"]))
