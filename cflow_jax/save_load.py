"""Saving and loading models, sweeps, monitors and in-progress fits (``cj.save``, ``cj.load``).

A checkpoint is a directory (``storage.io``: the format, atomic writes; ``storage.codec``:
configs and leaves; ``storage.templates``: the pytree a config rebuilds). ``load`` needs
nothing from the caller: it looks the config class up among the registered emission
families, rebuilds the config and an abstract model of it, and puts the stored leaves into
that structure. A monitor is a directory of model checkpoints and its rule
(``monitor.checkpoint``). This dispatcher sits above both (layer 5), so ``storage/`` imports
nothing of ``monitor/`` or ``fitting/``.
"""

from __future__ import annotations

from pathlib import Path

from cflow_jax.monitor import checkpoint as monitor_checkpoint
from cflow_jax.storage import io as checkpoint_io
from cflow_jax.storage.codec import FORMAT, VERSION
from cflow_jax.storage.io import exists

__all__ = ["save", "load", "exists", "FORMAT", "VERSION"]


def save(obj, path, overwrite: bool = False) -> Path:
    """Saves a model (any kind), a SweepResult or a monitor to the directory ``path``, atomically.

    An existing checkpoint at ``path`` is replaced only with ``overwrite=True`` (otherwise
    FileExistsError); a directory that is not a cflow_jax checkpoint is never replaced.
    Returns the path.
    """
    if monitor_checkpoint.is_monitor(obj):
        return monitor_checkpoint.save_monitor(obj, path, overwrite)
    return checkpoint_io.save_tree(obj, path, overwrite)


def load(path):
    """Loads what ``save`` wrote: a model (HMM) or a SweepResult (or a fit's EMState).

    Raises FileNotFoundError if nothing is at ``path`` and ValueError for a directory that
    is not a cflow_jax checkpoint, is truncated or corrupt, or names an unknown model kind.
    A monitor (``cj.fit_monitor``) loads with its models.
    """
    if monitor_checkpoint.is_monitor_checkpoint(path):
        return monitor_checkpoint.load_monitor(path)
    return checkpoint_io.load_tree(path)
