"""Alarms while an execution runs: has it left the success path?

A prefix's verdict ("a success if it ended here") is no alarm: a success that has not yet
reached its goal is judged a failure at every keyframe before its end. An alarm should fire
when the way the execution goes is unlike every success, however far it has come. The
columns that say so are running minima over the keyframes seen, so once one of them falls
below its level it stays there (the alarm latches):

``progress_deviation``          the worst keyframe against what successes score at that
                                point of the task (belief-aligned, Park et al. 2016)
``worst_stretch_deviation``     the worst two keyframes in a row
``log_likelihood_ratio_cusum``  the CUSUM of the goal model against the negative model
``dtw_open_end``                the time-warped distance of the execution so far to the best-
                                matching beginning of a training success (``monitor.dtw``)

A feature set's alarm uses those of its columns it has. Each column's level is fitted on the
out-of-fold training successes (scored by fold models that never saw them, as new executions
will be): ``margin`` spreads below the worst of their values, the spread being their standard
deviation floored at ``MIN_ALARM_SPREAD``. Few demonstrations give a dozen correlated values
whose quantiles say little about a new demonstration's successes; measured on held-out LASA
shapes (docs: monitoring with paths), a normal quantile below their mean alarmed 10-18 % of
held-out successes at a nominal 5 %, the worst value less one spread 4-8 %.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array

__all__ = ["ALARM_COLUMNS", "ALARM_MARGIN", "MIN_ALARM_SPREAD", "alarm_columns", "alarm_flags", "fit_alarm_levels"]

ALARM_COLUMNS: tuple[str, ...] = ("progress_deviation", "worst_stretch_deviation", "log_likelihood_ratio_cusum", "dtw_open_end")
"""The columns an alarm can watch (running minima: a prefix's value never rises)."""

ALARM_MARGIN = 1.0
"""Default distance of a level below the worst out-of-fold training success, in spreads."""

MIN_ALARM_SPREAD = 0.5
"""Floor of the successes' spread of a column's worst value (standardised deviations or nats): a
dozen successes of two demonstrations that happen to agree do not make a hair trigger."""


def alarm_columns(names) -> tuple[str, ...]:
    """The alarm columns among a feature set's column names, in ``ALARM_COLUMNS`` order."""
    return tuple(c for c in ALARM_COLUMNS if c in names)


def fit_alarm_levels(features: np.ndarray, names, margin: float = ALARM_MARGIN) -> tuple[tuple[str, ...], np.ndarray]:
    """(alarm column names, (A,) levels) from (R, F) whole-execution features of held-out
    successes with column ``names``; A = 0 when the set has no alarm column.
    level = min - margin * max(sd, MIN_ALARM_SPREAD) over the successes, per column."""
    if not (np.isfinite(margin) and margin >= 0):
        raise ValueError(f"alarm_margin must be a number >= 0 (spreads below the worst training success); got {margin}")
    columns = alarm_columns(names)
    if not columns:
        return columns, np.zeros(0)
    values = np.asarray(features, np.float64)[:, [list(names).index(c) for c in columns]]
    spread = np.maximum(values.std(axis=0, ddof=1) if len(values) > 1 else 0.0, MIN_ALARM_SPREAD)
    return columns, values.min(axis=0) - margin * spread


def alarm_flags(features: Array, positions, levels: Array) -> Array:
    """(..., F) features -> (...) bool: some alarm column (at ``positions``) below its level."""
    if len(positions) == 0:
        return jnp.zeros(features.shape[:-1], bool)
    return jnp.any(features[..., jnp.asarray(positions)] < levels, axis=-1)
