"""cflow_jax: Conditional Flow HMMs in JAX for goal models learned from keyframe demonstrations.

Public names are loaded on first use (``cj.fit`` imports the model code, ``cj.save`` orbax,
``cj.datasets`` the LASA data), so ``import cflow_jax`` and ``cflow-jax --help`` are fast.
Importing the package also turns on jax's persistent compilation cache
(``cflow_jax._compile_cache``; ``CFLOW_JAX_CACHE_DIR=off`` disables it).
"""

from __future__ import annotations

import importlib
import sys
import types
from typing import TYPE_CHECKING

from cflow_jax import _compile_cache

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
    "HMMConfig": "cflow_jax.emissions.base",
    "GaussianHMMConfig": "cflow_jax.emissions.gaussian",
    "CFlowHMMConfig": "cflow_jax.emissions.flow",
    "GenHMMConfig": "cflow_jax.emissions.genhmm",
    "fit": "cflow_jax.training",
    "SweepResult": "cflow_jax.sweep_result",
    "sweep": "cflow_jax.sweep",
    "load": "cflow_jax.checkpoint",
    "save": "cflow_jax.checkpoint",
    "HMM": "cflow_jax.hmm",
    "FitInfo": "cflow_jax.hmm",
    "filtered_posteriors": "cflow_jax.hmm",
    "gaussian_hmm": "cflow_jax.hmm",
    "log_likelihood": "cflow_jax.hmm",
    "posteriors": "cflow_jax.hmm",
    "sample": "cflow_jax.hmm",
    "sample_states": "cflow_jax.hmm",
    "terminal_probability": "cflow_jax.hmm",
    "log_terminal_probability": "cflow_jax.hmm",
    "viterbi": "cflow_jax.hmm",
    "Monitor": "cflow_jax.monitor",
    "fit_monitor": "cflow_jax.monitor",
    "monitor_features": "cflow_jax.monitor",
    "monitor_online": "cflow_jax.online",
    "KFreeMonitor": "cflow_jax.kfree",
    "fit_kfree_monitor": "cflow_jax.kfree",
    "CapacitySelection": "cflow_jax.capacity",
    "fine_tune": "cflow_jax.transfer",
    "state_traversal_transfer": "cflow_jax.transfer",
    "emission_parameters": "cflow_jax.parameters",
    "FitError": "cflow_jax._validation",
    "FewDemonstrationsWarning": "cflow_jax._validation",
    "MoreStatesThanKeyframesWarning": "cflow_jax._validation",
}
# public submodules
_MODULES = ("datasets", "metrics")

__all__ = sorted((*_NAMES, *_MODULES))


def __getattr__(name: str):
    if name in _NAMES:
        value = getattr(importlib.import_module(_NAMES[name]), name)
    elif name in _MODULES:
        value = importlib.import_module(f"{__name__}.{name}")
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    if name != "sweep":
        globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))


class _Package(types.ModuleType):
    """``cflow_jax.sweep`` is the function even after the submodule of that name is imported.

    (The import system binds a submodule as an attribute of its package; the function of
    the same name must win, as it did when the package imported everything eagerly.)
    """

    @property
    def sweep(self):
        from cflow_jax.sweep import sweep

        return self.__dict__.get("_sweep_override", sweep)

    @sweep.setter
    def sweep(self, value):
        if not isinstance(value, types.ModuleType):
            self.__dict__["_sweep_override"] = value

    @sweep.deleter
    def sweep(self):
        self.__dict__.pop("_sweep_override", None)


sys.modules[__name__].__class__ = _Package

if TYPE_CHECKING:  # for static analysis and editors; at run time the names load lazily
    from cflow_jax import datasets, metrics
    from cflow_jax._validation import FewDemonstrationsWarning, FitError, MoreStatesThanKeyframesWarning
    from cflow_jax.checkpoint import load, save
    from cflow_jax.data.demos import Demos
    from cflow_jax.data.io import load_csv, load_labelled, load_npz, save_csv, save_npz
    from cflow_jax.data.pca import PCA
    from cflow_jax.training import fit
    from cflow_jax.emissions.base import HMMConfig
    from cflow_jax.emissions.flow import CFlowHMMConfig
    from cflow_jax.emissions.gaussian import GaussianHMMConfig
    from cflow_jax.emissions.genhmm import GenHMMConfig
    from cflow_jax.hmm import (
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
    from cflow_jax.capacity import CapacitySelection
    from cflow_jax.kfree import KFreeMonitor, fit_kfree_monitor
    from cflow_jax.monitor import Monitor, fit_monitor, monitor_features
    from cflow_jax.online import monitor_online
    from cflow_jax.parameters import emission_parameters
    from cflow_jax.sweep import sweep
    from cflow_jax.sweep_result import SweepResult
    from cflow_jax.transfer import fine_tune, state_traversal_transfer
