"""Streaming a monitor: one execution, keyframe by keyframe, as the robot moves.

``stream = monitor.stream()`` keeps, for every model the monitor scores with (its fold models,
or its own model), the state of ``cflow_jax.monitor.steps``: the forward filter, and the
negative model's for a "contrast" monitor, plus running sums and minima. ``stream.step(x_t)``
costs one emission evaluation and one K x K forward step per model, in one program compiled
once per monitor (a reloaded copy of the same monitor reuses it), and returns

    p_success  the calibrated probability that the execution is a success if it ended here
               (after its last keyframe: ``monitor.predict_proba`` of the whole execution)
    alarm      whether it has left the success path (``cflow_jax.monitor.alarm``; latched)
    belief     (K,) p(s_t = k | x_{1:t}) under the monitor's own model
    features   (F,) the features the verdict is made on; keyframe: its 0-based index

``stream.reset()`` starts the next execution. ``stream.state()`` is a snapshot (numpy arrays)
that ``monitor.stream(state=...)`` continues from, e.g. in a restarted process; a snapshot of
another monitor is refused. A bad keyframe raises ValueError and leaves the state as it was.
"""

from __future__ import annotations

import hashlib
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cflow_jax.inference.sequential import log_filter_step, log_predict_step
from cflow_jax.model.hmm import emission_log_likes, scoring_model
from cflow_jax.monitor.features import feature_names, negative_log_likes, step_function
from cflow_jax.monitor.steps import init_carry

__all__ = ["MonitorStream", "StreamOutput", "monitor_fingerprint"]


class StreamOutput(NamedTuple):
    """One keyframe's verdict. p_success: float; alarm: bool; belief: (K,); features: (F,); keyframe: int."""

    p_success: float
    alarm: bool
    belief: np.ndarray
    features: np.ndarray
    keyframe: int


def monitor_fingerprint(monitor) -> str:
    """A hash of everything a monitor decides with (rule, models, references, settings)."""
    h = hashlib.sha256()
    h.update(repr((monitor.kind, monitor.feature_set, monitor.computed, monitor.predict_with, monitor.alarm_columns)).encode())
    parts = (monitor.weights, monitor.bias, monitor.feature_mean, monitor.feature_scale, monitor.feature_low, monitor.feature_high,
             monitor.calibration, monitor.alarm_level, monitor.proba_slope, monitor.proba_intercept, monitor.model,
             monitor.reference, monitor.fold_models, monitor.fold_reference)
    for leaf in jax.tree_util.tree_leaves(parts):
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(str((a.dtype, a.shape)).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _scorers(monitor) -> tuple[list, list]:
    """(models, references) the monitor's features come from: its fold models, or its own model."""
    if monitor.predict_with == "folds":
        return [scoring_model(m) for m in monitor.fold_models], list(monitor.fold_reference)
    return [scoring_model(monitor.model)], [monitor.reference]


def _columns(monitor, num_features: int):
    """The positions of the monitor's columns among its scoring set's (a static tuple), or None."""
    if monitor.computed is None or monitor.computed == monitor.feature_set:
        return None
    every = feature_names(monitor.computed, num_features)
    return tuple(every.index(c) for c in feature_names(monitor.feature_set, num_features))


def _stack(trees):
    """The trees stacked along a new leading axis (one vmapped program for every fold model), or
    None when they differ in structure (e.g. fold models of different configs)."""
    structures = {jax.tree_util.tree_structure(t) for t in trees}
    if len(structures) != 1:
        return None
    return jax.tree_util.tree_map(lambda *leaves: jnp.stack(leaves), *trees)


def _one_scorer(feature_set: str, model, reference, carry, x):
    step = step_function(model, reference, feature_set)
    return step(carry, x, emission_log_likes(model, x), negative_log_likes(reference, x))


@partial(jax.jit, static_argnames=("feature_set", "columns", "mean_of_folds", "num_features", "stacked"))
def _step(params, carries, x, *, feature_set: str, columns, mean_of_folds: bool, num_features: int, stacked: bool):
    """One keyframe for every scoring model: -> (carries, (2 + K + F,) [p, alarm, belief, features])
    (one array: one transfer to the host per keyframe)."""
    models, references, main, rule, calibration = params
    one = partial(_one_scorer, feature_set)
    if stacked:  # the fold models stacked: one vmapped step
        scorers, rows, beliefs = jax.vmap(one, in_axes=(0, 0, 0, None))(models, references, carries["scorers"], x)
    else:
        outs = [one(m, r, c, x) for m, r, c in zip(models, references, carries["scorers"])]
        scorers, rows, beliefs = [o[0] for o in outs], jnp.stack([o[1] for o in outs]), jnp.stack([o[2] for o in outs])
    features = jnp.mean(rows, axis=0) if mean_of_folds else rows[0]
    if columns is not None:  # the chosen set's columns of the computed set
        features = features[jnp.asarray(columns)]
    if calibration is not None:
        features = features - calibration
    if mean_of_folds:  # the belief of the monitor's own model, filtered alongside the fold models
        log_filtered, _ = log_filter_step(carries["main"], emission_log_likes(main, x))
        main_next = log_predict_step(log_filtered, main.log_transition)
    else:
        log_filtered, main_next = beliefs[0], carries["main"]
    p = rule.probability(rule.decide(features))
    alarm = rule.alarm(features, num_features)
    out = jnp.concatenate([jnp.stack([p, alarm.astype(p.dtype)]), jnp.exp(log_filtered).astype(p.dtype), features.astype(p.dtype)])
    return {"scorers": scorers, "main": main_next}, out


class MonitorStream:
    """Monitors one execution at a time, keyframe by keyframe (module docstring)."""

    def __init__(self, monitor, state=None):
        if getattr(monitor, "model", None) is None:
            raise ValueError("this monitor holds no model (fitted from features): fit it with cj.fit_monitor to stream it")
        self.monitor = monitor
        self.num_features = monitor.model.num_features
        self.num_states = monitor.model.num_states
        models, references = _scorers(monitor)
        starts = [init_carry(m, r) for m, r in zip(models, references)]
        stacked = [_stack(models), _stack(references), _stack(starts)]
        if len(models) > 1 and all(t is not None for t in stacked):
            models, references, starts = stacked
        else:
            stacked = None
        self._params = (models, references, scoring_model(monitor.model), monitor.rule_only(), monitor.calibration)
        self._static = dict(feature_set=monitor.scoring_set, columns=_columns(monitor, self.num_features),
                            mean_of_folds=monitor.predict_with == "folds",
                            num_features=self.num_features, stacked=stacked is not None)
        self._fingerprint = monitor_fingerprint(monitor)
        self._start = {"scorers": starts, "main": monitor.model.log_initial}
        self.reset()
        if state is not None:
            self._restore(state)

    def reset(self) -> None:
        """Forgets the execution so far: the next keyframe is the first of a new execution."""
        self._carries = self._start
        self._keyframe = 0

    @property
    def keyframe(self) -> int:
        """How many keyframes of the current execution have been stepped."""
        return self._keyframe

    def _check(self, x) -> jax.Array:
        try:
            a = np.asarray(x, np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"a keyframe must be {self.num_features} numbers; got {x!r}") from None
        if a.ndim == 2 and a.shape[0] == 1:
            a = a[0]
        if a.shape != (self.num_features,):
            raise ValueError(f"a keyframe must have shape ({self.num_features},), one value per feature of the model; got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"the keyframe has NaN or infinite values at positions {np.flatnonzero(~np.isfinite(a)).tolist()}: pass finite numbers")
        return jnp.asarray(a, self.monitor.weights.dtype)

    def step(self, x) -> StreamOutput:
        """Adds keyframe x ((D,) in the data's units) to the execution. -> StreamOutput."""
        x = self._check(x)  # before any state changes: a bad keyframe loses nothing
        carries, out = _step(self._params, self._carries, x, **self._static)
        out = np.asarray(out)
        self._carries = carries
        index = self._keyframe
        self._keyframe += 1
        k = self.num_states
        return StreamOutput(float(out[0]), bool(out[1] > 0.5), out[2:2 + k], out[2 + k:], index)

    def state(self) -> dict:
        """A snapshot of the stream (numpy arrays): ``monitor.stream(state=...)`` continues from it."""
        return {"monitor": self._fingerprint, "keyframe": self._keyframe,
                "carries": jax.tree_util.tree_map(np.asarray, self._carries)}

    def _restore(self, state) -> None:
        if not isinstance(state, dict) or "monitor" not in state or "carries" not in state:
            raise ValueError("state must be a snapshot from stream.state()")
        if state["monitor"] != self._fingerprint:
            raise ValueError("this stream state was taken from another monitor (its fingerprint differs from this monitor's): "
                             "continue it with the monitor it came from, or start afresh with monitor.stream()")
        structure = jax.tree_util.tree_structure(self._start)
        leaves = jax.tree_util.tree_leaves(state["carries"])
        self._carries = jax.tree_util.tree_unflatten(structure, [jnp.asarray(a) for a in leaves])
        self._keyframe = int(state["keyframe"])
