"""distrax, imported on first use (not at ``import cflow_jax``: it brings TensorFlow Probability's
JAX substrate and scipy, about 0.8 s), with the deprecation warnings its import raises on
this jax silenced."""

from __future__ import annotations

import sys
import warnings

from cflow_jax._utils.process_state import SWAP_LOCK


def distrax():
    """The distrax module (its first import under ``SWAP_LOCK``: catch_warnings swaps the
    process' warning filters)."""
    module = sys.modules.get("distrax")
    if module is not None:
        return module
    with SWAP_LOCK, warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        import distrax as module
    return module
