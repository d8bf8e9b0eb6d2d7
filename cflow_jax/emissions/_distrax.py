"""distrax, imported on first use (not at ``import cflow_jax``: it brings TensorFlow Probability's
JAX substrate and scipy, about 0.8 s), with the deprecation warnings its import raises on
this jax silenced."""

from __future__ import annotations

import warnings


def distrax():
    """The distrax module."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        import distrax as module
    return module
