"""Indexing small concrete arrays on the host.

``a[i]`` on a jax array runs a gather (or dynamic-slice) program, compiled once per shape of
``a`` and of the index: picking sweep members, subsets of demonstrations and stacked fold
models compiled hundreds of these tiny programs in the test suite (about 20-50 ms each,
tracing and lowering included), and a user's first call pays them too. On the CPU a concrete
array is indexed in numpy instead and put back on the device with ``jax.device_put``, which
compiles nothing (``jnp.asarray`` of a numpy array compiles a small program per shape); traced
arrays and other backends keep jax's indexing (the data stays on the accelerator).
"""

from __future__ import annotations

import jax
import numpy as np


def take(a, index):
    """``a[index]``: numpy arrays as numpy; concrete jax arrays on the CPU through the host
    (a jax array again, same dtype); tracers, arrays spread over other processes and arrays on
    other backends as jax indexing."""
    if isinstance(a, np.ndarray):
        return a[index]
    if (isinstance(a, jax.core.Tracer) or not isinstance(a, jax.Array) or not a.is_fully_addressable
            or jax.default_backend() != "cpu"):
        return a[index]
    return jax.device_put(np.asarray(a)[index])  # jnp.asarray would compile a copy program per shape


def take_tree(tree, index):
    """``take(leaf, index)`` of every leaf of a pytree."""
    return jax.tree_util.tree_map(lambda leaf: take(leaf, index), tree)
