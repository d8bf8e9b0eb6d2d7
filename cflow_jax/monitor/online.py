"""Online monitoring: the monitor's features and verdict at every keyframe of an execution.

One forward pass gives the features of every prefix x_{1:t}; the classifier is applied at
every t. A prefix is judged as if the execution ended there, so the terminal probability is
low until the model reaches an end state and ``first_alarm`` (the first prefix classified as
failure) fires early on successes too. Two alarms one can act on:

* ``settled_alarm``: the first keyframe after which the verdict never recovers (-1 when the
  execution ends as a success). It needs the whole execution, so it localises a failure
  after the fact: where the execution left the success path for good.
* ``deviation_alarm``: the first keyframe at which the execution has left the success path:
  one of the monitor's alarm columns (progress deviation, worst stretch, the CUSUM of the
  log-likelihood ratio; ``cflow_jax.monitor.alarm``) falls below its level, fitted on the
  out-of-fold training successes. -1 for a set without alarm columns.

``probability`` is ``predict_proba`` of every prefix; a stream (``monitor.stream()``) gives the
same values one keyframe at a time.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cflow_jax.data.demos import Demos, length_mask
from cflow_jax.monitor.features import prefix_features_of, prepare
from cflow_jax.monitor.fitted import Monitor

Array = jax.Array

__all__ = ["OnlineResult", "monitor_online", "prefix_scoring_features"]


class OnlineResult(NamedTuple):
    """Keyframe-by-keyframe monitoring of executions (leading R axis dropped for one demo).

    features: (R, T_max, F) the monitor's scoring features of each prefix x_{1:t}
        (t = index + 1; ``monitor.scoring_features`` of the truncated demo); NaN past each length.
    decision: (R, T_max) the monitor's decision value of each prefix; NaN past each length.
    success: (R, T_max) bool, decision >= 0 ("success if it ended here"); False past each length.
    mask: (R, T_max) bool, True on real keyframes.
    first_alarm: (R,) int32, the first keyframe index (0-based) whose prefix is classified
        as failure, or -1 if none is.
    final_success: (R,) bool, the verdict on the whole execution (= monitor.predict).
    settled_alarm: (R,) int32, the first keyframe from which every prefix is classified as
        failure; -1 when the whole execution is a success.
    deviation_alarm: (R,) int32, the first keyframe at which ``alarm`` is raised; -1 if none is.
    probability: (R, T_max) calibrated p(success) of each prefix; NaN past each length.
    alarm: (R, T_max) bool, the monitor's alarm after each keyframe (latched); False past each length.
    """

    features: Array
    decision: Array
    success: Array
    mask: Array
    first_alarm: Array
    final_success: Array
    settled_alarm: Array
    deviation_alarm: Array
    probability: Array
    alarm: Array


def prefix_scoring_features(monitor: Monitor, demos: Demos) -> Array:
    """Scoring features of every prefix (checked demos). -> (R, T_max, F)."""
    fs, dim = monitor.scoring_set, monitor.model.num_features
    if monitor.predict_with == "folds":
        per_fold = [prefix_features_of(m, p, demos, fs) for m, p in zip(monitor.fold_models, monitor.fold_reference)]
        return monitor.chosen_columns(jnp.mean(jnp.stack(per_fold), axis=0), dim)
    f = monitor.chosen_columns(prefix_features_of(monitor.model, monitor.reference, demos, fs), dim)
    return f - monitor.calibration if monitor.predict_with == "calibrated" else f


def _first(flags: Array) -> Array:
    return jnp.where(jnp.any(flags, axis=1), jnp.argmax(flags, axis=1), -1).astype(jnp.int32)


@partial(jax.jit, static_argnames="num_features")
def _online(monitor: Monitor, features: Array, lengths: Array, num_features: int) -> OnlineResult:
    num_steps = features.shape[1]
    mask = length_mask(lengths, num_steps)
    decision = monitor.decide(features)
    alarm = mask & monitor.alarm(features, num_features)
    success = mask & (decision >= 0)
    final = jnp.take_along_axis(success, (lengths - 1)[:, None], axis=1)[:, 0]
    last_success = jnp.max(jnp.where(success, jnp.arange(num_steps)[None, :], -1), axis=1)
    settled = jnp.where(final, -1, last_success + 1).astype(jnp.int32)
    nan = jnp.asarray(jnp.nan, features.dtype)
    return OnlineResult(
        features=jnp.where(mask[..., None], features, nan),
        decision=jnp.where(mask, decision, nan),
        success=success,
        mask=mask,
        first_alarm=_first(mask & (decision < 0)),
        final_success=final,
        settled_alarm=settled,
        deviation_alarm=_first(alarm),
        probability=jnp.where(mask, monitor.probability(decision), nan),
        alarm=alarm,
    )


def monitor_online(*args) -> OnlineResult:
    """Scores executions keyframe by keyframe (one forward pass per scoring model, all prefixes).

    Call as ``monitor_online(monitor, demos)`` (the monitor's own model) or
    ``monitor_online(model, monitor, demos)``. demos: one (T, D) array, or Demos / a list of
    (T_i, D) arrays; for a single array the result has no leading R axis. The features of
    each prefix equal ``monitor.scoring_features`` of the truncated demo, and at the last
    keyframe those of the whole demo. See the module docstring for the alarms.
    """
    if len(args) == 2:
        monitor, demo_or_demos = args
        model = None
    elif len(args) == 3:
        model, monitor, demo_or_demos = args
    else:
        raise TypeError("call monitor_online(monitor, demos) or monitor_online(model, monitor, demos)")
    if not isinstance(monitor, Monitor):
        raise ValueError(f"monitor must be a Monitor (cj.fit_monitor); got {type(monitor).__name__}")
    model, _ = monitor._model_and_demos((demo_or_demos,) if model is None else (model, demo_or_demos))
    single = not isinstance(demo_or_demos, (Demos, list, tuple)) and np.ndim(demo_or_demos) == 2
    demos = prepare(model, [demo_or_demos] if single else demo_or_demos)
    if monitor.model is None or monitor.predict_with == "full":
        monitor_used = monitor.replace(model=model)
    else:
        monitor_used = monitor
    features = prefix_scoring_features(monitor_used, demos).astype(monitor.weights.dtype)
    result = _online(monitor.rule_only(), features, demos.lengths, model.num_features)
    if single:
        result = OnlineResult(*(a[0] for a in result))
    return result
