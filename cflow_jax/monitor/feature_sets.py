"""The monitoring feature sets: their columns and what each needs fitted, without jax.

Every column is a number per execution (and per prefix), higher = more like a success
(``monitor.steps`` and ``monitor.dtw`` give the formulas). A set is a tuple of column names;
``GOAL_DIMENSIONS`` stands for D columns, one per data dimension. The command line states
the sets in its help, so this module imports nothing heavy.
"""

from __future__ import annotations

__all__ = [
    "FEATURE_SETS",
    "GOAL_DIMENSIONS",
    "check_feature_set",
    "feature_names",
    "fixed_columns",
    "needs_failures",
    "needs_goal",
    "needs_goal_dims",
    "needs_negative",
    "needs_progress",
    "needs_reference",
    "needs_successes",
    "num_columns",
    "uses_negatives",
]

_THESIS = ("log_likelihood_per_keyframe", "log_terminal_probability")
_PREDICTIVE = _THESIS + ("min_predictive_log_likelihood", "last_predictive_log_likelihood", "progress_deviation")
_PATH = ("progress_deviation", "worst_stretch_deviation", "goal_model_log_likelihood")
_CONTRAST = ("log_likelihood_ratio_per_keyframe", "min_log_likelihood_ratio", "log_likelihood_ratio_cusum")
_DTW = ("dtw_to_successes", "dtw_to_failures", "dtw_open_end")
GOAL_DIMENSIONS = "goal_log_likelihood_by_dimension"
"""Stands for D columns in ``FEATURE_SETS``, "goal_log_likelihood_0" .. "_{D-1}"."""

FEATURE_SETS: dict[str, tuple[str, ...]] = {
    "thesis": _THESIS,
    "predictive": _PREDICTIVE,
    "goal": _THESIS + ("goal_log_likelihood",),
    "goal_dims": _THESIS + (GOAL_DIMENSIONS,),
    "all": _PREDICTIVE + ("goal_log_likelihood", GOAL_DIMENSIONS),
    "path": _THESIS + (GOAL_DIMENSIONS,) + _PATH,
    "contrast": _THESIS + (GOAL_DIMENSIONS,) + _CONTRAST,
    "dtw": _THESIS + _DTW,
    "every": _PREDICTIVE + ("goal_log_likelihood", GOAL_DIMENSIONS) + _PATH[1:] + _CONTRAST + _DTW,
}
"""Column names of every feature set (``GOAL_DIMENSIONS``: one column per data dimension).
"all" holds every column of the goal model's thesis, predictive and goal families; "path" adds
to "goal_dims" where the execution leaves the success path and the goal under the model's own
emission; "contrast" adds to "goal_dims" the log-likelihood ratio against a negative model (the
same kind fitted on the training negatives): its mean, its worst keyframe and its CUSUM; "dtw"
adds to the thesis' two the time-warped distances to the nearest training success and failure
(``monitor.dtw``); "every" holds every column of every set (what ``feature_set="auto"``
computes and chooses from)."""


def check_feature_set(feature_set) -> str:
    if feature_set not in FEATURE_SETS:
        raise ValueError(f"feature_set must be one of {sorted(FEATURE_SETS)}; got {feature_set!r}")
    return feature_set


def feature_names(feature_set: str, dim: int | None = None) -> tuple[str, ...]:
    """The column names of a feature set for data of dimension ``dim`` (needed by the sets
    with ``GOAL_DIMENSIONS``, whose D columns are "goal_log_likelihood_0" .. "_{D-1}")."""
    names = FEATURE_SETS[check_feature_set(feature_set)]
    if GOAL_DIMENSIONS not in names:
        return names
    if dim is None or dim < 1:
        raise ValueError(f"feature set {feature_set!r} has one column per data dimension: give dim >= 1; got {dim!r}")
    i = names.index(GOAL_DIMENSIONS)
    return names[:i] + tuple(f"goal_log_likelihood_{d}" for d in range(dim)) + names[i + 1:]


def num_columns(feature_set: str, dim: int) -> int:
    """How many columns a feature set has for data of dimension ``dim``."""
    return len(feature_names(feature_set, dim))


def fixed_columns(feature_set: str) -> int:
    """The columns of a set that do not come one per data dimension (all of a fixed-width set)."""
    return len(FEATURE_SETS[feature_set]) - needs_goal_dims(feature_set)


def needs_goal_dims(feature_set: str) -> bool:
    return GOAL_DIMENSIONS in FEATURE_SETS[feature_set]


def needs_progress(feature_set: str) -> bool:
    return "progress_deviation" in FEATURE_SETS[feature_set]


def needs_negative(feature_set: str) -> bool:
    """Whether the set has columns of a negative model (the log-likelihood ratio)."""
    return "log_likelihood_ratio_per_keyframe" in FEATURE_SETS[feature_set]


def needs_goal(feature_set: str) -> bool:
    """Whether the set has a column of the goal Gaussian (whole or by dimension)."""
    return "goal_log_likelihood" in FEATURE_SETS[feature_set] or needs_goal_dims(feature_set)


def needs_successes(feature_set: str) -> bool:
    """Whether the set has DTW columns against the training successes."""
    return bool({"dtw_to_successes", "dtw_open_end"} & set(FEATURE_SETS[feature_set]))


def needs_failures(feature_set: str) -> bool:
    """Whether the set has the DTW column against the training failures."""
    return "dtw_to_failures" in FEATURE_SETS[feature_set]


def uses_negatives(feature_set: str) -> bool:
    """Whether the set fits something on the training negatives (a negative model, failure
    references): every negative must then be held out by a fold to be scored out of fold."""
    return needs_negative(feature_set) or needs_failures(feature_set)


def needs_reference(feature_set: str) -> bool:
    """Whether the set has columns fitted on training data (a Reference)."""
    return needs_progress(feature_set) or needs_goal(feature_set) or uses_negatives(feature_set) or needs_successes(feature_set)
