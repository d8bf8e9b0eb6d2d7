"""distrax, imported on first use (not at ``import cflow_jax``: it brings TensorFlow Probability's
JAX substrate and scipy, about 0.8 s), with the deprecation warnings its import raises on
this jax silenced."""

from __future__ import annotations

import contextlib
import warnings

from cflow_jax._utils.process_state import import_quietly


@contextlib.contextmanager
def _no_deprecation_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        yield


def distrax():
    """The distrax module."""
    return import_quietly("distrax", _no_deprecation_warnings)
