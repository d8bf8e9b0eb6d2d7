"""When the capacity search stops: a level clearly worse than the best, not one within the noise.

The search (``fitting.capacity``) fits the levels in order, from the Gaussian end to the
sharpest flow. A level that overfits is far below the best and the ones after it further
still; a level a little below the best, within what the held-out sequences vary by, tells
nothing, and stopping there cost the flow its best level where the curve dips and rises
(docs/flow_cost.md). So a level stops the search only when its held-out log-likelihoods are
below the best level's by more than ``STOP_Z`` standard errors of their paired difference.

A level is also raced where there are many demonstrations: its first ``RACE_FOLDS`` folds are
fitted first, and when on the demonstrations those folds hold out (at least
``RACE_MIN_DEMOS`` of them) it is already clearly worse than the best, its other folds are not
fitted (``raced_out``). A level that overfits shows it on any few demonstrations; the search's
cost then grows with one round of folds per rejected level, not with all of them. The race
compares whole demonstrations (a demonstration's sequences summed), because the sequences of
one demonstration vary together: on LASA with 5 demos (2 in a race) per-sequence errors made a
level within the noise on all folds look 5 standard errors worse on the first two.
"""

from __future__ import annotations

import numpy as np

STOP_Z = 2.0
"""A level stops the search when it is this many standard errors below the best (``clearly_worse``)."""


RACE_FOLDS = 2
"""A level's first round: this many folds, fitted before its others (``raced_out``)."""

RACE_MIN_DEMOS = 6
"""A level is raced only when its first folds hold out at least this many demonstrations (fewer
give no usable standard error)."""


def held_out_per_sequence(members: list, folds: np.ndarray) -> np.ndarray:
    """(R,) float64: every sequence's log p(x) under the model of the fold that held it out
    (members: [(fold model, (R,) log p(x))] in fold order)."""
    out = np.full(len(folds), np.nan)
    for f, (_, ll) in enumerate(members):
        out[folds == f] = np.asarray(ll, np.float64)[folds == f]
    return out


def can_race(folds: np.ndarray, demos: np.ndarray) -> bool:
    """Whether a level may be raced: more than ``RACE_FOLDS`` folds, the first of which hold out at
    least ``RACE_MIN_DEMOS`` demonstrations. folds, demos: (R,) fold and demonstration index of
    each sequence."""
    return int(folds.max()) + 1 > RACE_FOLDS and len(np.unique(demos[folds < RACE_FOLDS])) >= RACE_MIN_DEMOS


def raced_out(level: np.ndarray, best: np.ndarray, folds: np.ndarray, demos: np.ndarray, num_fitted: int) -> bool:
    """Whether a level fitted on its first ``num_fitted`` folds only is already clearly worse than
    the best level on the demonstrations those folds hold out (each demonstration's sequences
    summed; a race needs ``can_race``). level, best: (R,) held-out log-likelihoods (level's NaN
    outside the fitted folds); folds: (R,) fold of each sequence; demos: (R,) int demonstration
    index of each sequence."""
    seen = folds < num_fitted
    inverse = np.unique(demos[seen], return_inverse=True)[1]
    return clearly_worse(np.bincount(inverse, weights=level[seen]), np.bincount(inverse, weights=best[seen]))


def clearly_worse(level: np.ndarray, best: np.ndarray, z: float = STOP_Z) -> bool:
    """Whether a level's held-out log-likelihoods (R,) are below the best level's (R,) by more
    than ``z`` standard errors of their summed paired difference (a dip within the noise of
    the sequences is not a reason to stop; a level that overfits is far below)."""
    diff = best - level
    if not np.all(np.isfinite(diff)):
        return True
    spread = np.std(diff, ddof=1) * np.sqrt(len(diff)) if len(diff) > 1 else 0.0
    return float(diff.sum()) > z * spread
