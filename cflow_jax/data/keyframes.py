"""Keyframes from dense trajectories: what a robot records, turned into what the models learn from.

A goal model learns from a few keyframes per demonstration; a robot records a dense
trajectory (T samples of D features, with timestamps). ``keyframes`` picks K of them:

* ``"pauses"`` (the default, ``DEFAULT_KEYFRAME_METHOD``): where the demonstrator paused. In
  kinaesthetic teaching the teacher stops at every keyframe, so each run of samples slower
  than ``threshold`` times the reference speed (the median speed while moving: samples
  faster than 5 % of the peak, so that long dwells do not pull it down) is one pause, and its
  keyframe is the slowest sample of the run (the middle one of a tie). K differs between
  demonstrations, as the teacher's keyframes do.
* ``"uniform"``: ``num_keyframes`` points evenly spaced in time (interpolated linearly).
* ``"arc_length"``: ``num_keyframes`` points evenly spaced along the path (interpolated).
* ``"every"``: every ``every``-th sample.

Every method keeps the first and the last sample. ``OnlineKeyframes`` picks them message by
message, for a monitor fed from a live stream. This module needs numpy alone.
"""

from __future__ import annotations

from collections import deque
from typing import Sequence

import numpy as np

__all__ = ["DEFAULT_KEYFRAME_METHOD", "KEYFRAME_METHODS", "keyframes", "keyframe_demos", "OnlineKeyframes"]

KEYFRAME_METHODS = ("pauses", "uniform", "arc_length", "every")
DEFAULT_KEYFRAME_METHOD = "pauses"
DEFAULT_NUM_KEYFRAMES = 8  # uniform / arc_length; LASA keyframe sequences have 5 to 8
DEFAULT_PAUSE_THRESHOLD = 0.2  # a pause: slower than 20 % of the median moving speed
MOVING_FRACTION = 0.05  # samples faster than 5 % of the peak speed count as moving


def _check_trajectory(trajectory, timestamps) -> tuple[np.ndarray, np.ndarray]:
    """(T, D) float64 trajectory and (T,) strictly increasing float64 times (sample index by default)."""
    try:
        x = np.asarray(trajectory, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"the trajectory is not numeric: {e}") from None
    if x.ndim != 2:
        hint = " (for a single feature use x[:, None])" if x.ndim == 1 else ""
        raise ValueError(f"a trajectory must have shape (T, D); got shape {x.shape}{hint}")
    if x.shape[0] < 2 or x.shape[1] < 1:
        raise ValueError(f"a trajectory needs at least 2 samples of at least 1 feature; got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(x), axis=1))[0])
        raise ValueError(f"the trajectory holds NaN or inf values (first at sample {bad}): remove or impute them")
    if timestamps is None:
        return x, np.arange(x.shape[0], dtype=np.float64)
    t = np.asarray(timestamps, dtype=np.float64)
    if t.shape != (x.shape[0],):
        raise ValueError(f"timestamps must have shape ({x.shape[0]},), one per sample; got {t.shape}")
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise ValueError("timestamps must be finite and strictly increasing")
    return x, t


def _speeds(x: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(T,) speed at every sample: central differences inside, one-sided at the ends."""
    step = np.linalg.norm(np.diff(x, axis=0), axis=1) / np.diff(t)
    return np.concatenate([step[:1], (step[:-1] + step[1:]) / 2, step[-1:]])


def reference_speed(speeds: np.ndarray) -> float:
    """The median speed while moving (samples faster than MOVING_FRACTION of the peak)."""
    peak = float(np.max(speeds, initial=0.0))
    moving = speeds[speeds > MOVING_FRACTION * peak]
    return float(np.median(moving)) if moving.size else 0.0


def _pause_indices(x, t, threshold: float, num_keyframes: int | None) -> np.ndarray:
    speeds = _speeds(x, t)
    slow = speeds < threshold * reference_speed(speeds)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], slow.astype(np.int8), [0]])))
    picks, depths = [], []
    for start, stop in zip(edges[::2], edges[1::2]):
        if start == 0 or stop == len(x):
            continue  # a pause at either end is the first / last sample, kept anyway
        run = speeds[start:stop]
        slowest = np.flatnonzero(run <= run.min() * (1 + 1e-9) + 1e-300)
        picks.append(start + int(slowest[len(slowest) // 2]))
        depths.append(run.min())
    if num_keyframes is not None and len(picks) > num_keyframes - 2:
        keep = np.sort(np.argsort(depths, kind="stable")[: num_keyframes - 2])
        picks = [picks[i] for i in keep]
    return np.array([0, *picks, len(x) - 1])


def _interpolate(x: np.ndarray, position: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """x at the targets, linear in a non-decreasing position (T,) (ties: any of the equal points)."""
    right = np.clip(np.searchsorted(position, targets, side="right"), 1, len(position) - 1)
    left = right - 1
    span = position[right] - position[left]
    w = np.where(span > 0, (targets - position[left]) / np.where(span > 0, span, 1.0), 0.0)
    out = x[left] + w[:, None] * (x[right] - x[left])
    out[0], out[-1] = x[0], x[-1]
    return out


def keyframes(trajectory, method: str = DEFAULT_KEYFRAME_METHOD, num_keyframes: int | None = None,
              timestamps=None, *, threshold: float = DEFAULT_PAUSE_THRESHOLD, every: int = 10,
              return_times: bool = False):
    """Keyframes of one dense trajectory: (T, D) -> (K, D) float64 (module docstring: the methods).

    trajectory: (T, D) array, T >= 2 samples of D features. method: "pauses" (default),
        "uniform", "arc_length" or "every". num_keyframes: K for "uniform" and "arc_length"
        (default 8); for "pauses" at most K (the deepest pauses are kept); ignored by "every".
    timestamps: optional (T,) strictly increasing times (seconds); default the sample index.
        "uniform" spaces keyframes evenly in these times and "pauses" measures speed in them.
    threshold: "pauses": a sample slower than threshold x the median moving speed is pausing.
    every: "every": the sample step. return_times: also return the (K,) keyframe times.
    The first and the last sample are always the first and the last keyframe. "pauses" and
    "every" return recorded samples; "uniform" and "arc_length" points interpolated on the
    path. Returns (K, D), or ((K, D), (K,)) with return_times. Raises ValueError for a
    trajectory that is not (T, D) with T >= 2, NaN / inf values, or an unknown method.
    """
    if method not in KEYFRAME_METHODS:
        raise ValueError(f"unknown keyframe method {method!r}; known: {', '.join(KEYFRAME_METHODS)}")
    x, t = _check_trajectory(trajectory, timestamps)
    if num_keyframes is not None and (int(num_keyframes) != num_keyframes or num_keyframes < 2):
        raise ValueError(f"num_keyframes must be an integer >= 2 (the first and last sample); got {num_keyframes}")
    if method == "pauses":
        if not threshold > 0:
            raise ValueError(f"threshold must be > 0; got {threshold}")
        index = _pause_indices(x, t, float(threshold), num_keyframes)
        out, times = x[index], t[index]
    elif method == "every":
        if int(every) != every or every < 1:
            raise ValueError(f"every must be an integer >= 1; got {every}")
        index = np.unique(np.append(np.arange(0, len(x), int(every)), len(x) - 1))
        out, times = x[index], t[index]
    else:
        k = DEFAULT_NUM_KEYFRAMES if num_keyframes is None else int(num_keyframes)
        if method == "uniform":
            position = t
        else:
            position = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(x, axis=0), axis=1))])
        targets = np.linspace(position[0], position[-1], k)
        out = _interpolate(x, position, targets)
        times = targets if method == "uniform" else np.interp(targets, position, t)
    return (out, times) if return_times else out


def keyframe_demos(trajectories: Sequence, method: str = DEFAULT_KEYFRAME_METHOD, ids=None, timestamps=None, **options):
    """``keyframes`` of every trajectory, as one ``Demos`` (R sequences of K_i keyframes).

    trajectories: a list of R (T_i, D) arrays. ids: optional (R,) demonstration ids (default
        none: each sequence its own). timestamps: optional list of R (T_i,) arrays (or None).
    options: the other ``keyframes`` arguments (num_keyframes, threshold, every).
    A ValueError names the trajectory that failed.
    """
    from cflow_jax.data.demos import Demos

    if timestamps is None:
        timestamps = [None] * len(trajectories)
    if len(timestamps) != len(trajectories):
        raise ValueError(f"timestamps must give one entry per trajectory ({len(trajectories)}); got {len(timestamps)}")
    sequences = []
    for i, (x, t) in enumerate(zip(trajectories, timestamps)):
        try:
            sequences.append(keyframes(x, method, timestamps=t, **options))
        except ValueError as e:
            raise ValueError(f"trajectory {i}: {e}") from None
    return Demos.from_sequences(sequences, ids=ids)


class OnlineKeyframes:
    """Keyframes picked sample by sample, as a robot streams its state to a monitor.

    method: "every" (every ``every``-th sample) or "pauses": a keyframe at the first speed
        minimum of each pause, emitted one sample later, when the speed rises again (the
        offline "pauses" takes a pause's slowest sample: the same point while the robot
        holds still); pauses count once the robot has moved (as offline, a pause at the start
        is the first sample). reference_speed: the pause speed scale (default: the median
        moving speed of the last ``window`` samples seen; sensor noise while the robot rests
        at the start then looks like motion, so give the scale of recorded demonstrations:
        ``OnlineKeyframes.from_trajectories``). threshold: as in ``keyframes``.
    ``push(sample, t=None)`` takes one (D,) sample (t: its time, default the sample count)
    and returns a (D,) keyframe or None; the first sample is always a keyframe.
    ``finish()`` ends the trajectory: the last sample when it is no keyframe yet, else None.
    """

    def __init__(self, method: str = "every", every: int = 10, threshold: float = DEFAULT_PAUSE_THRESHOLD,
                 reference_speed: float | None = None, window: int = 1000):
        if method not in ("every", "pauses"):
            raise ValueError(f"unknown online keyframe method {method!r}; known: every, pauses")
        if int(every) != every or every < 1 or not threshold > 0:
            raise ValueError(f"every must be an integer >= 1 and threshold > 0; got {every}, {threshold}")
        self.method, self.every, self.threshold = method, int(every), float(threshold)
        self.fixed_reference, self.window = reference_speed, int(window)
        self.reset()

    @classmethod
    def from_trajectories(cls, trajectories, timestamps=None, **options) -> "OnlineKeyframes":
        """A "pauses" selector whose reference speed is the median moving speed of recorded
        (T_i, D) trajectories (timestamps: optional list of (T_i,) times); options: threshold, window."""
        timestamps = [None] * len(trajectories) if timestamps is None else timestamps
        speeds = [reference_speed(_speeds(*_check_trajectory(x, t))) for x, t in zip(trajectories, timestamps)]
        return cls("pauses", reference_speed=float(np.median(speeds)), **options)

    def reset(self) -> None:
        """Starts the next trajectory."""
        self._count = 0
        self._last = self._last_t = self._last_speed = None
        self._last_emitted = False
        self._in_pause = self._moved = False
        self._speeds: deque = deque(maxlen=self.window)

    def _reference(self) -> float:
        if self.fixed_reference is not None:
            return float(self.fixed_reference)
        return reference_speed(np.asarray(self._speeds)) if self._speeds else 0.0

    def push(self, sample, t: float | None = None) -> np.ndarray | None:
        """One (D,) sample in; a (D,) keyframe (the sample, or for "pauses" the one before) or None."""
        x = np.asarray(sample, dtype=np.float64).reshape(-1)
        if not np.all(np.isfinite(x)):
            raise ValueError(f"sample {self._count} holds NaN or inf values")
        t = float(self._count if t is None else t)
        previous, previous_t = self._last, self._last_t
        if previous is not None and (x.shape != previous.shape or not t > previous_t):
            raise ValueError(f"sample {self._count}: expected shape {previous.shape} and a time after {previous_t}")
        out = None
        if previous is None:
            out = x
        elif self.method == "every":
            out = x if self._count % self.every == 0 else None
        else:
            speed = float(np.linalg.norm(x - previous)) / (t - previous_t)
            last, scale = self._last_speed, self.threshold * self._reference()
            slow = last is not None and last < scale
            if not slow:
                self._in_pause = False
                self._moved = self._moved or (last is not None and last > 0)
            elif speed >= last and self._moved and not self._in_pause:
                self._in_pause = True
                out = previous if not self._last_emitted else None
            self._speeds.append(speed)
            self._last_speed = speed
        self._last_emitted = out is x
        self._last, self._last_t = x, t
        self._count += 1
        return None if out is None else out.copy()

    def finish(self) -> np.ndarray | None:
        """The last sample as the final keyframe; resets. None when nothing came, when the last
        sample already was a keyframe, or ("pauses") when the robot ends in the pause whose
        keyframe was already given (the offline method likewise keeps no pause at the end)."""
        done = self._last is None or self._last_emitted or self._in_pause
        out = None if done else self._last.copy()
        self.reset()
        return out
