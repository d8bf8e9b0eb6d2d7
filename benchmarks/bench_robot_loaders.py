"""``cj.load_rosbag`` against reading the same bags with rosbags alone.

    .venv/bin/python benchmarks/bench_robot_loaders.py [--bags 100] [--messages 1000] [--repeats 3]

Writes ``--bags`` ROS 2 bags (MCAP storage) of ``--messages`` PoseStamped messages each (a
reach that pauses at three waypoints, 100 Hz) into a temporary directory, then times, median
of ``--repeats`` runs, ``load_rosbag(dir, "/pose", keyframes="pauses")`` (read, position x, y,
z of every message, keyframes, Demos) against the plain rosbags loop: ``AnyReader`` and
``deserialize`` of every message, its position into a numpy array, no keyframing. Prints
both, the ratio and the keyframes found per bag. Target: load_rosbag <= 5 s for 100 x 1,000
messages on 2 cores.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import time_repeats  # noqa: E402

from rosbags.highlevel import AnyReader  # noqa: E402
from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

import cflow_jax as cj  # noqa: E402

POSE = "geometry_msgs/msg/PoseStamped"


def reach(num: int, rng) -> np.ndarray:
    """(num, 3) positions: from the origin through three waypoints, dwelling 10 % of the time at each."""
    waypoints = np.array([[0, 0, 0], [0.3, 0.1, 0.2], [0.5, 0.4, 0.2], [0.8, 0.4, 0.5]]) + rng.normal(0, 0.01, (4, 3))
    move, dwell = num // 5, num // 10
    parts = [np.repeat(waypoints[:1], num - 3 * (move + dwell), axis=0)]
    for a, b in zip(waypoints[:-1], waypoints[1:]):
        s = 0.5 - 0.5 * np.cos(np.linspace(0, np.pi, move))[:, None]
        parts += [a + s * (b - a), np.repeat(b[None], dwell, axis=0)]
    return np.concatenate(parts)[:num]


def write_bags(root: Path, num_bags: int, num_messages: int) -> None:
    store = get_typestore(Stores.LATEST)
    types = store.types
    rng = np.random.default_rng(0)
    for b in range(num_bags):
        with Writer(root / f"demo_{b:03d}", version=9, storage_plugin=StoragePlugin.MCAP) as writer:
            connection = writer.add_connection("/pose", POSE, typestore=store)
            for i, (x, y, z) in enumerate(reach(num_messages, rng)):
                stamp = types["builtin_interfaces/msg/Time"](sec=i // 100, nanosec=(i % 100) * 10_000_000)
                pose = types["geometry_msgs/msg/Pose"](
                    position=types["geometry_msgs/msg/Point"](x=x, y=y, z=z),
                    orientation=types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))
                message = types[POSE](header=types["std_msgs/msg/Header"](stamp=stamp, frame_id="base"), pose=pose)
                writer.write(connection, 1_000_000_000 + i * 10_000_000, store.serialize_cdr(message, POSE))


def rosbags_alone(root: Path) -> list[np.ndarray]:
    store = get_typestore(Stores.LATEST)
    out = []
    for path in sorted(root.iterdir()):
        with AnyReader([path], default_typestore=store) as reader:
            connections = [c for c in reader.connections if c.topic == "/pose"]
            rows = []
            for connection, _, raw in reader.messages(connections=connections):
                p = reader.deserialize(raw, connection.msgtype).pose.position
                rows.append((p.x, p.y, p.z))
            out.append(np.array(rows))
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bags", type=int, default=100)
    parser.add_argument("--messages", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        write_bags(root, args.bags, args.messages)
        ours = time_repeats(lambda: cj.load_rosbag(root, "/pose", keyframes="pauses"), args.repeats, warmup=1)
        alone = time_repeats(lambda: rosbags_alone(root), args.repeats, warmup=0)
        demos, _, _ = cj.load_rosbag(root, "/pose", keyframes="pauses")
    ours_s, alone_s = statistics.median(ours), statistics.median(alone)
    lengths = np.asarray(demos.lengths)
    print(f"{args.bags} ROS 2 bags (MCAP) x {args.messages} PoseStamped, median of {args.repeats}:")
    print(f"  cj.load_rosbag(keyframes='pauses'): {ours_s:.3f} s  (keyframes per bag {lengths.min()}..{lengths.max()})")
    print(f"  rosbags alone (AnyReader + deserialize, no keyframes): {alone_s:.3f} s")
    print(f"  ratio load_rosbag / rosbags alone: {ours_s / alone_s:.2f}")


if __name__ == "__main__":
    main()
