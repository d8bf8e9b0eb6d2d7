"""When the capacity search stops: a level clearly worse than the best, not one within the noise.

The search (``fitting.capacity``) fits the levels in order, from the Gaussian end to the
sharpest flow. A level that overfits is far below the best and the ones after it further
still; a level a little below the best, within what the held-out sequences vary by, tells
nothing, and stopping there cost the flow its best level where the curve dips and rises
(docs/flow_cost.md). So a level stops the search only when its held-out log-likelihoods are
below the best level's by more than ``STOP_Z`` standard errors of their paired difference.
"""

from __future__ import annotations

import numpy as np

STOP_Z = 2.0
"""A level stops the search when it is this many standard errors below the best (``clearly_worse``)."""


def held_out_per_sequence(members: list, folds: np.ndarray) -> np.ndarray:
    """(R,) float64: every sequence's log p(x) under the model of the fold that held it out
    (members: [(fold model, (R,) log p(x))] in fold order)."""
    out = np.empty(len(folds))
    for f, (_, ll) in enumerate(members):
        out[folds == f] = np.asarray(ll, np.float64)[folds == f]
    return out


def clearly_worse(level: np.ndarray, best: np.ndarray, z: float = STOP_Z) -> bool:
    """Whether a level's held-out log-likelihoods (R,) are below the best level's (R,) by more
    than ``z`` standard errors of their summed paired difference (a dip within the noise of
    the sequences is not a reason to stop; a level that overfits is far below)."""
    diff = best - level
    if not np.all(np.isfinite(diff)):
        return True
    spread = np.std(diff, ddof=1) * np.sqrt(len(diff)) if len(diff) > 1 else 0.0
    return float(diff.sum()) > z * spread
