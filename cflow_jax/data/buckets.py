"""Padding a batch to a few standard shapes, so that scoring calls reuse compiled programs.

Every distinct (R, T_max) of a batch compiles its own scoring program. The public scoring
functions therefore pad the number of sequences R and the padded length T_max up to the
next *bucket* (``bucket``: every integer up to 8, then four sizes per doubling: 10, 12, 14,
16, 20, 24, 28, 32, 40, ...; at most 25 % padding), score, and cut the result back. Padded
keyframes are zeros past each length (masked, as in any padded batch); padded sequences
are one keyframe of zeros whose results are dropped. Each sequence is scored on its own
(vmap), so the kept results equal those of the unpadded call.

Only batches of at most ``MAX_PADDED_ELEMENTS`` values (R x T_max x D, e.g. 100 x 50 x 8) are
padded: there a call costs about a millisecond and a new program about a second of
compilation. Larger batches keep their own shape (and program), because on CPU their run
time grows with the padding (up to 1.56x) and they are usually scored in one fixed shape.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from cflow_jax._utils.host_arrays import to_device
from cflow_jax.data.demos import Demos

EXACT_UP_TO = 8
MAX_PADDED_ELEMENTS = 1 << 17


def bucket(n: int) -> int:
    """The smallest bucket size >= n (n >= 1): n itself up to 8, then multiples of 2^(b-3) for n in [2^(b-1), 2^b)."""
    n = int(n)
    if n <= EXACT_UP_TO:
        return max(n, 1)
    step = 1 << (n.bit_length() - 3)
    return -(-n // step) * step


def pad_to_buckets(demos: Demos, steps: bool = True, dtype=None) -> Demos:
    """Demos (R, T_max, D) -> Demos (bucket(R), bucket(T_max), D) as device arrays of ``dtype``
    (default: x's); padded on the host (one copy), unchanged when already a bucket shape or too large.

    steps=False pads R only (for draws whose random keys are split over the T_max steps)."""
    r, t, d = demos.x.shape
    rb, tb = bucket(r), (bucket(t) if steps else t)
    if (rb, tb) == (r, t) or rb * tb * d > MAX_PADDED_ELEMENTS:
        return Demos(x=jnp.asarray(demos.x, dtype), lengths=jnp.asarray(demos.lengths))
    source = np.asarray(demos.x)
    x = np.zeros((rb, tb, d), source.dtype)
    x[:r, :t] = source
    lengths = np.concatenate([np.asarray(demos.lengths, np.int32), np.ones(rb - r, np.int32)])
    return Demos(x=to_device(x, dtype), lengths=to_device(lengths))
