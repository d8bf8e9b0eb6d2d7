"""``cflow-jax monitor --monitor DIR --stream``: a saved monitor judging keyframes piped in as they come.

Standard input: one keyframe per line, its D values separated by commas (or spaces); a blank
line ends the execution (the next line starts a new one). Standard output: one JSON object per
keyframe, written as soon as it is read::

    {"execution": 0, "keyframe": 3, "p_success": 0.91, "alarm": false, "belief": [0.0, 0.1, 0.9]}

A line that is not a keyframe of the monitor's dimension gets {"execution", "keyframe", "error"}
instead, and the execution goes on as if it had not been sent. The process pays start-up and
compilation once and then answers each keyframe in about a millisecond.

``--bag PATH --topic T`` replays a recorded bag instead (``cj.iter_rosbag``): its messages are
keyframed as they come (``cj.OnlineKeyframes``: at pauses, or every N messages) and each
keyframe is judged, its record with the message's ``time`` in seconds; the bag is one execution.
"""

from __future__ import annotations

import json
import sys


def parse_keyframe(line: str, dim: int) -> list[float]:
    """The D values of one input line. Raises ValueError with what to send."""
    parts = [p for p in line.replace(",", " ").split()]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"a keyframe line holds {dim} numbers separated by commas; got {line.strip()!r}") from None
    if len(values) != dim:
        raise ValueError(f"a keyframe line holds {dim} numbers (one per feature of the model); got {len(values)}: {line.strip()!r}")
    return values


def verdict_record(step) -> dict:
    """The JSON fields of one keyframe's verdict (``MonitorStream.step``'s output), rounded."""
    return {"p_success": round(step.p_success, 6), "alarm": step.alarm, "belief": [round(float(b), 6) for b in step.belief]}


def run_stream(monitor, lines=None, out=None) -> int:
    """Streams ``lines`` (default stdin) through ``monitor.stream()``, writing JSON lines to ``out``."""
    lines = sys.stdin if lines is None else lines
    out = sys.stdout if out is None else out
    stream = monitor.stream()
    dim = stream.num_features
    execution = 0
    for line in lines:
        if not line.strip():
            if stream.keyframe:
                stream.reset()
                execution += 1
            continue
        record = {"execution": execution, "keyframe": stream.keyframe}
        try:
            step = stream.step(parse_keyframe(line, dim))
            record.update(verdict_record(step))
        except ValueError as e:
            record["error"] = str(e)
        out.write(json.dumps(record) + "\n")
        out.flush()
    return 0


def online_selector(spec: str):
    """``cj.OnlineKeyframes`` from the command line's ``--keyframes``: "pauses" or "every:N"."""
    from cflow_jax.data.keyframes import OnlineKeyframes

    method, _, every = spec.partition(":")
    if method == "pauses" and not every:
        return OnlineKeyframes("pauses")
    if method == "every" and every.isdigit() and int(every) >= 1:
        return OnlineKeyframes("every", every=int(every))
    raise SystemExit(f"error: --keyframes takes 'pauses' or 'every:N' (N >= 1); got {spec!r}")


def run_bag_replay(monitor, path: str, topic: str, fields=None, keyframes: str = "pauses", out=None) -> int:
    """Replays one bag's messages on ``topic`` through an online keyframe selector and
    ``monitor.stream()``, one JSON line per keyframe to ``out`` (default stdout)."""
    from cflow_jax.data.rosbag import iter_rosbag

    out = sys.stdout if out is None else out
    selector = online_selector(keyframes)
    stream = monitor.stream()

    def judge(keyframe, time):
        step = stream.step(keyframe)
        record = {"execution": 0, "keyframe": step.keyframe, "time": round(time, 6), **verdict_record(step)}
        out.write(json.dumps(record) + "\n")
        out.flush()

    time = None
    try:
        for time, sample in iter_rosbag(path, topic, fields):
            keyframe = selector.push(sample, time)
            if keyframe is not None:
                judge(keyframe, time)
        last = selector.finish()
        if last is not None:
            judge(last, time)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    if time is None:
        raise SystemExit(f"error: {path} holds no message on {topic}")
    return 0
