"""The verdict's anchor on the successes: a failure subtler than the training ones must not pass.

A classifier fitted on successes against the failures it was shown puts its boundary between
the two; a new failure nearer to the successes than any training failure then passes (measured:
reaches trained on stops at 50-70 % of the way and tested on stops at 82-92 %: ROC AUC 0.98,
one stop in ten caught). The anchor moves the boundary up to the successes' own lower edge
where that edge lies above it, so that an execution is a success only when the classifier says
so AND its decision is typical of the training successes.

The edge is a one-sided prediction bound (level 1 - alpha) for the worst execution of a new
successful demonstration, from the training successes' out-of-fold rows grouped by fold (a
fold holds out whole demonstrations): w_g = the smallest decision of fold g's successes,
n = the number of folds, and

    L = mean(w) - t_{n-1}(1 - alpha) * max(sd(w), MIN_ANCHOR_SPREAD) * sqrt(1 + 1/n),

Student's t bound for one new draw of a normal w. The verdict's boundary is max(0, L): the
decision is shifted by ``shift = max(0, L)``, so ``decision >= 0`` keeps meaning success. Under
the normal model of w, a new successful demonstration's worst execution is rejected by the
anchor with probability at most alpha (``ANCHOR_ALPHA``). Few folds give a wide bound (t_1 is
6.3 at alpha = 0.05): with two training demonstrations the anchor almost never moves the
boundary, and the classifier decides alone. An in-sample monitor (no folds) has no anchor.

``p_value`` is the matching probability: P(a new demonstration's worst success scores at most
this decision) under the same t model; the anchor rejects exactly where it is below alpha
(and the classifier where the decision, already shifted, is below 0).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

Array = jax.Array

__all__ = ["ANCHOR_ALPHA", "MIN_ANCHOR_SPREAD", "SuccessAnchor", "anchor_p_values", "anchor_statistics", "fit_anchor"]

ANCHOR_ALPHA = 0.05
"""Default false-rejection rate of the anchor (``cj.fit_monitor(anchor_alpha=...)``; None: no anchor)."""

MIN_ANCHOR_SPREAD = 0.1
"""Floor of sd(w) (decision units, logits): folds whose worst successes agree do not make a hair trigger."""


@struct.dataclass
class SuccessAnchor:
    """The verdict's anchor (module docstring), in the shifted decision's units.

    shift: () how far the boundary was moved up (0 where the classifier's own lies above L);
    mean, spread: () mean and (floored) sd of the folds' worst success decisions, shifted;
    count: the number of folds n; alpha: the false-rejection rate the bound was set at.
    """

    shift: Array
    mean: Array
    spread: Array
    count: int = struct.field(pytree_node=False)
    alpha: float = struct.field(pytree_node=False)


def _t():
    from scipy import stats  # a jax dependency; imported on first use like the other host-side statistics

    return stats.t


def anchor_statistics(decisions: np.ndarray, labels: np.ndarray, folds: np.ndarray, alpha: float | None):
    """(shift, mean of the folds' worst success decisions, their floored sd, n) in the rule's own units,
    or None where alpha is None or fewer than two folds hold successes (module docstring).
    decisions, labels, folds: (N,) a rule's decisions of its training rows, bool labels, folds (-1: none)."""
    if alpha is None:
        return None
    if not 0.0 < alpha < 0.5:
        raise ValueError(f"anchor_alpha must lie in (0, 0.5) (the anchor's false-rejection rate), or be None; got {alpha!r}")
    d, y, f = np.asarray(decisions, np.float64), np.asarray(labels, bool), np.asarray(folds)
    held = y & (f >= 0) & np.isfinite(d)
    groups = np.unique(f[held])
    if groups.size < 2:
        return None
    worst = np.array([d[held & (f == g)].min() for g in groups])
    n = worst.size
    spread = max(float(worst.std(ddof=1)), MIN_ANCHOR_SPREAD)
    level = float(worst.mean()) - float(_t().ppf(1.0 - alpha, n - 1)) * spread * np.sqrt(1.0 + 1.0 / n)
    return max(0.0, level), float(worst.mean()), spread, int(n)


def fit_anchor(decisions: np.ndarray, labels: np.ndarray, folds: np.ndarray, alpha: float | None, dtype) -> SuccessAnchor | None:
    """The SuccessAnchor of a rule (``anchor_statistics``), its mean in the shifted units; or None."""
    stats = anchor_statistics(decisions, labels, folds, alpha)
    if stats is None:
        return None
    shift, mean, spread, n = stats
    return SuccessAnchor(shift=jnp.asarray(shift, dtype), mean=jnp.asarray(mean - shift, dtype), spread=jnp.asarray(spread, dtype),
                         count=n, alpha=float(alpha))


def anchor_p_values(anchor: SuccessAnchor, decisions) -> np.ndarray:
    """(R,) P(T_{n-1} <= (d - mean) / (spread sqrt(1 + 1/n))) of shifted decisions d (R,)."""
    d = np.asarray(decisions, np.float64)
    n = anchor.count
    z = (d - float(anchor.mean)) / (float(anchor.spread) * np.sqrt(1.0 + 1.0 / n))
    return _t().cdf(z, n - 1)
