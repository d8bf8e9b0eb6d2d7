"""cflow_jax: Conditional Flow HMMs in JAX for goal models learned from keyframe demonstrations.

Public names are loaded on first use (``cj.fit`` imports the model code, ``cj.save`` orbax,
``cj.datasets`` the LASA data), so ``import cflow_jax`` and ``cflow-jax --help`` are fast.
Importing the package also turns on jax's persistent compilation cache
(``cflow_jax._utils.compile_cache``; ``CFLOW_JAX_CACHE_DIR=off`` disables it).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from cflow_jax._utils import compile_cache as _compile_cache

__version__ = "0.1.0"

_compile_cache.enable()

# public name -> module that defines it
_NAMES = {
    "Demos": "cflow_jax.data.demos",
    "PCA": "cflow_jax.data.pca",
    "load_csv": "cflow_jax.data.io",
    "load_labelled": "cflow_jax.data.io",
    "load_npz": "cflow_jax.data.io",
    "save_csv": "cflow_jax.data.io",
    "save_npz": "cflow_jax.data.io",
    "keyframes": "cflow_jax.data.keyframes",
    "keyframe_demos": "cflow_jax.data.keyframes",
    "OnlineKeyframes": "cflow_jax.data.keyframes",
    "load_rosbag": "cflow_jax.data.rosbag",
    "iter_rosbag": "cflow_jax.data.rosbag",
    "load_lerobot": "cflow_jax.data.lerobot",
    "load_robomimic": "cflow_jax.data.robomimic",
    "HMMConfig": "cflow_jax.emissions.base",
    "GaussianHMMConfig": "cflow_jax.emissions.gaussian",
    "CFlowHMMConfig": "cflow_jax.emissions.flow",
    "GenHMMConfig": "cflow_jax.emissions.genhmm",
    "fit": "cflow_jax.fitting.training",
    "SweepResult": "cflow_jax.results.sweep_result",
    "sweep": "cflow_jax.fitting.sweep",
    "load": "cflow_jax.save_load",
    "save": "cflow_jax.save_load",
    "HMM": "cflow_jax.model.hmm",
    "FitInfo": "cflow_jax.model.hmm",
    "filtered_posteriors": "cflow_jax.model.hmm",
    "gaussian_hmm": "cflow_jax.model.hmm",
    "log_likelihood": "cflow_jax.model.hmm",
    "posteriors": "cflow_jax.model.hmm",
    "sample": "cflow_jax.model.hmm",
    "sample_states": "cflow_jax.model.hmm",
    "terminal_probability": "cflow_jax.model.hmm",
    "log_terminal_probability": "cflow_jax.model.hmm",
    "viterbi": "cflow_jax.model.hmm",
    "Monitor": "cflow_jax.monitor.fit",
    "fit_monitor": "cflow_jax.monitor.fit",
    "monitor_features": "cflow_jax.monitor.fit",
    "monitor_online": "cflow_jax.monitor.online",
    "KFreeMonitor": "cflow_jax.monitor.kfree",
    "fit_kfree_monitor": "cflow_jax.monitor.kfree",
    "CapacitySelection": "cflow_jax.results.capacity_selection",
    "fine_tune": "cflow_jax.transfer.target_model",
    "state_traversal_transfer": "cflow_jax.transfer.target_model",
    "emission_parameters": "cflow_jax.model.parameters",
    "FitError": "cflow_jax.data.validation",
    "FewDemonstrationsWarning": "cflow_jax.data.validation",
    "MoreStatesThanKeyframesWarning": "cflow_jax.data.validation",
}
# public submodules
_MODULES = ("datasets", "metrics", "plots", "sklearn")
# cj.sklearn needs the sklearn extra: `from cflow_jax import *` does not import it
_OPTIONAL_MODULES = ("sklearn",)

__all__ = sorted((*_NAMES, *(m for m in _MODULES if m not in _OPTIONAL_MODULES)))


def __getattr__(name: str):
    if name in _NAMES:
        value = getattr(importlib.import_module(_NAMES[name]), name)
    elif name in _MODULES:
        value = importlib.import_module(f"{__name__}.{name}")
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))


if TYPE_CHECKING:  # for static analysis and editors; at run time the names load lazily
    from cflow_jax import datasets, metrics
    from cflow_jax.data.validation import FewDemonstrationsWarning, FitError, MoreStatesThanKeyframesWarning
    from cflow_jax.save_load import load, save
    from cflow_jax.data.demos import Demos
    from cflow_jax.data.io import load_csv, load_labelled, load_npz, save_csv, save_npz
    from cflow_jax.data.keyframes import OnlineKeyframes, keyframe_demos, keyframes
    from cflow_jax.data.lerobot import load_lerobot
    from cflow_jax.data.robomimic import load_robomimic
    from cflow_jax.data.rosbag import iter_rosbag, load_rosbag
    from cflow_jax.data.pca import PCA
    from cflow_jax.fitting.training import fit
    from cflow_jax.emissions.base import HMMConfig
    from cflow_jax.emissions.flow import CFlowHMMConfig
    from cflow_jax.emissions.gaussian import GaussianHMMConfig
    from cflow_jax.emissions.genhmm import GenHMMConfig
    from cflow_jax.model.hmm import (
        HMM,
        FitInfo,
        filtered_posteriors,
        gaussian_hmm,
        log_likelihood,
        posteriors,
        sample,
        sample_states,
        log_terminal_probability,
        terminal_probability,
        viterbi,
    )
    from cflow_jax.results.capacity_selection import CapacitySelection
    from cflow_jax.monitor.kfree import KFreeMonitor, fit_kfree_monitor
    from cflow_jax.monitor.fit import Monitor, fit_monitor, monitor_features
    from cflow_jax.monitor.online import monitor_online
    from cflow_jax.model.parameters import emission_parameters
    from cflow_jax.fitting.sweep import sweep
    from cflow_jax.results.sweep_result import SweepResult
    from cflow_jax.transfer.target_model import fine_tune, state_traversal_transfer
