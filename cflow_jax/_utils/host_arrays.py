"""Small concrete arrays between host and device without compiling a program.

Two common calls compile a tiny program per shape: ``jnp.asarray`` of a numpy array (a copy
program, ``jit(stage)`` in jax's compile log) and ``a[i]`` of a jax array (a gather or dynamic
slice). Picking sweep members, subsets of demonstrations and stacked fold models, and putting
padded batches, loaded checkpoints and sweep grids on the device compiled hundreds of these in
the test suite (about 20-50 ms each, tracing and lowering included), and a user's first calls
pay them too. ``to_device`` uses ``jax.device_put``, which compiles nothing; ``take`` indexes
a concrete CPU array in numpy; traced arrays and other backends keep jax's indexing (the data
stays on the accelerator).
"""

from __future__ import annotations

import jax
import numpy as np


def to_device(a, dtype=None) -> jax.Array:
    """``jnp.asarray(a, dtype)`` for a host array (numpy, scalar): the same canonical dtype, no
    program compiled."""
    return jax.device_put(np.asarray(a, dtype))


def take(a, index):
    """``a[index]``: numpy arrays as numpy; concrete jax arrays on the CPU through the host
    (a jax array again, same dtype); tracers, arrays spread over other processes and arrays on
    other backends as jax indexing."""
    concrete_on_cpu = (isinstance(a, jax.Array) and not isinstance(a, jax.core.Tracer) and a.is_fully_addressable
                       and jax.default_backend() == "cpu")
    return to_device(np.asarray(a)[index]) if concrete_on_cpu else a[index]


def take_tree(tree, index):
    """``take(leaf, index)`` of every leaf of a pytree."""
    return jax.tree_util.tree_map(lambda leaf: take(leaf, index), tree)
