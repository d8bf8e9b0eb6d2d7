"""Padding a batch to a few standard shapes, so that scoring calls reuse compiled programs.

Every distinct (R, T_max) of a batch compiles its own scoring program. The public scoring
functions therefore pad the number of sequences R and the padded length T_max up to the
next *bucket* (``bucket``: every integer up to 8, then four sizes per doubling: 10, 12, 14,
16, 20, 24, 28, 32, 40, ...; at most 25 % padding), score, and cut the result back. Padded
keyframes are zeros past each length (masked, as in any padded batch); padded sequences
are one keyframe of zeros whose results are dropped. Each sequence is scored on its own
(vmap), so the kept results equal those of the unpadded call.
"""

from __future__ import annotations

import jax.numpy as jnp

from cflow_jax.data.demos import Demos

EXACT_UP_TO = 8


def bucket(n: int) -> int:
    """The smallest bucket size >= n (n >= 1): n itself up to 8, then multiples of 2^(b-3) for n in [2^(b-1), 2^b)."""
    n = int(n)
    if n <= EXACT_UP_TO:
        return max(n, 1)
    step = 1 << (n.bit_length() - 3)
    return -(-n // step) * step


def pad_to_buckets(demos: Demos, steps: bool = True) -> Demos:
    """Demos (R, T_max, D) -> Demos (bucket(R), bucket(T_max), D), the input when it is already a bucket shape.

    steps=False pads R only (for draws whose random keys are split over the T_max steps)."""
    r, t, _ = demos.x.shape
    rb, tb = bucket(r), (bucket(t) if steps else t)
    if (rb, tb) == (r, t):
        return demos
    x = jnp.pad(demos.x, ((0, rb - r), (0, tb - t), (0, 0)))
    lengths = jnp.concatenate([demos.lengths, jnp.ones((rb - r,), demos.lengths.dtype)])
    return Demos(x=x, lengths=lengths)
