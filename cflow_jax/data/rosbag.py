"""Demonstrations from ROS bags: ROS 1 ``.bag`` files and ROS 2 bags (sqlite3 or MCAP storage).

Reads through ``rosbags`` (pure Python, no ROS install: ``pip install 'cflow_jax[ros]'``).
One bag is one demonstration, its id the bag's name (the file or directory name without
its suffix); with ``episode_topic``, every message on that topic starts an episode, and the
messages of ``topic`` from one marker to the next form one demonstration, id
``"<bag name>:<k>"`` (messages before the first marker are dropped). Times are the bag's
receive timestamps, in seconds.

Fields are dotted paths into the message (``cflow_jax.data.ros_fields``: ``pose.position.x``,
``position[3]``, ``data[0:3]``, ``pose.position``); without ``fields``, a message type's
``DEFAULT_FIELDS`` are read. Labels: a dict ``{bag name or episode id: label}``, a CSV file
(columns ``demo_id,label``, e.g. beside the bags), or ``"names"``: a bag whose name holds
"fail", "unsuccess" or "near_miss" is a failure (0), else one holding "success" a success
(1) (``robot_files.label_from_name``).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterator

import numpy as np

from cflow_jax.data.robot_files import finish, require
from cflow_jax.data.ros_fields import check_fields, describe_fields, extract

__all__ = ["DEFAULT_FIELDS", "load_rosbag", "iter_rosbag"]

DEFAULT_FIELDS = {
    "geometry_msgs/msg/PoseStamped": ("pose.position.x", "pose.position.y", "pose.position.z"),
    "geometry_msgs/msg/Pose": ("position.x", "position.y", "position.z"),
    "geometry_msgs/msg/PointStamped": ("point.x", "point.y", "point.z"),
    "sensor_msgs/msg/JointState": ("position",),
    "std_msgs/msg/Float64MultiArray": ("data",),
    "std_msgs/msg/Float32MultiArray": ("data",),
}
BAG_SUFFIXES = (".bag", ".mcap", ".db3")
CHUNK = 4096  # messages deserialized / viewed together
_TYPESTORE = []


def _default_typestore():
    """The typestore for bags that embed no message definitions (ROS 2 types of the latest release)."""
    if not _TYPESTORE:
        typesys = require("rosbags.typesys", "ros", "rosbags")
        _TYPESTORE.append(typesys.get_typestore(typesys.Stores.LATEST))
    return _TYPESTORE[0]


def _is_bag(path: Path) -> bool:
    return (path.is_file() and path.suffix in BAG_SUFFIXES) or (path.is_dir() and (path / "metadata.yaml").is_file())


def bag_paths(paths) -> list[Path]:
    """The bags named by paths: bags, or directories holding bags (their bag children, sorted)."""
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    bags = []
    for path in map(Path, paths):
        if not path.exists():
            raise FileNotFoundError(f"no such bag or directory: {path}")
        if _is_bag(path):
            bags.append(path)
        elif path.is_dir():
            found = sorted(p for p in path.iterdir() if _is_bag(p))
            if not found:
                raise ValueError(f"{path} is no ROS bag and holds none (.bag, .mcap, .db3 files or bag directories)")
            bags += found
        else:
            raise ValueError(f"{path} is not a ROS bag: expected a .bag / .mcap / .db3 file or a bag directory")
    if not bags:
        raise ValueError("no bag given")
    return bags


def bag_name(path) -> str:
    """A bag's demonstration id: its file name without the suffix, or its directory's name."""
    path = Path(path)
    return path.stem if path.is_file() else path.name


class _Bag:
    """One open bag: its connections, and per message type the typestore of the bag's own
    definition (parsed once per definition across bags: opening a bag stays cheap)."""

    def __init__(self, path: Path):
        self.path, self.is2 = path, path.suffix != ".bag"
        module = require("rosbags.rosbag2" if self.is2 else "rosbags.rosbag1", "ros", "rosbags")
        self.reader = module.Reader(path)

    def __enter__(self):
        self.reader.open()
        self.connections = list(self.reader.connections)
        return self

    def __exit__(self, *exc):
        self.reader.close()

    @property
    def topics(self) -> dict[str, tuple[str, int]]:
        """{topic: (message type, message count)}."""
        out: dict = {}
        for c in self.connections:
            out[c.topic] = (c.msgtype, out.get(c.topic, (None, 0))[1] + c.msgcount)
        return out

    def typestore(self, connection):
        key = (connection.msgtype, connection.digest, connection.msgdef.data)
        if key not in _TYPESTORES:
            if len(_TYPESTORES) > 1000:
                _TYPESTORES.clear()
            _TYPESTORES[key] = _definition_typestore(connection)
        return _TYPESTORES[key]

    def messages(self, connections):
        return self.reader.messages(connections=connections)


_TYPESTORES: dict = {}  # (type, digest, definition) -> typestore


def _definition_typestore(connection):
    """A typestore holding a connection's embedded message definition (the default one without)."""
    typesys = require("rosbags.typesys", "ros", "rosbags")
    definition, kind = connection.msgdef.data, connection.msgdef.format.name
    if kind == "NONE" or not definition:
        return _default_typestore()
    if kind == "MSG":
        types = typesys.get_types_from_msg(definition, connection.msgtype)
    else:
        separator = "=" * 80 + "\n"
        parts = definition.split(separator)[1:] if definition.startswith(separator + "IDL: ") else [definition]
        types = {}
        for part in parts:
            types.update(typesys.get_types_from_idl(part.split("\n", 1)[1] if part.startswith("IDL: ") else part))
    store = typesys.get_typestore(typesys.Stores.EMPTY)
    store.register(types)
    return store


def _holdings(bag) -> str:
    return "; ".join(f"{topic} ({msgtype}, {count} messages)" for topic, (msgtype, count) in sorted(bag.topics.items()))


def _connections(bag, topic: str, where) -> list:
    connections = [c for c in bag.connections if c.topic == topic]
    if not connections:
        raise ValueError(f"{where} has no topic {topic!r}; it holds: {_holdings(bag) or 'no topics'}")
    types = sorted({c.msgtype for c in connections})
    if len(types) > 1:
        raise ValueError(f"{where}: topic {topic!r} carries several message types {types}")
    return connections


def _fields(fields, msgtype: str, typestore, where) -> tuple[str, ...]:
    if fields is None:
        if msgtype not in DEFAULT_FIELDS:
            listing = "\n  ".join(describe_fields(msgtype, typestore))
            raise ValueError(f"{where}: no default fields for {msgtype}: pass fields=[...], dotted paths into "
                             f"the message; its fields are:\n  {listing}")
        return DEFAULT_FIELDS[msgtype]
    fields = (fields,) if isinstance(fields, str) else tuple(fields)
    if not fields:
        raise ValueError(f"{where}: fields is empty")
    check_fields(fields, msgtype, typestore, where)
    return fields


def _chunks(bag, topic: str, fields, where) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """(times (n,) int ns, values (n, D)) of the topic's messages, CHUNK at a time."""
    connections = _connections(bag, topic, where)
    msgtype = connections[0].msgtype
    store = bag.typestore(connections[0])
    fields = _fields(fields, msgtype, store, where)
    deserialize = store.deserialize_cdr if bag.is2 else store.deserialize_ros1
    times, raws = [], []

    def flush():
        values = extract(raws, fields, msgtype, store, deserialize, cdr=bag.is2)
        return np.asarray(times, dtype=np.int64), values

    for _, timestamp, raw in bag.messages(connections=connections):
        times.append(timestamp)
        raws.append(raw)
        if len(raws) == CHUNK:
            yield flush()
            times, raws = [], []
    if raws:
        yield flush()


def _read(path: Path, topic: str, fields, episode_topic: str | None):
    """[(times (T,) ns, values (T, D), episode index or None)] of one bag."""
    with _Bag(path) as bag:
        parts = list(_chunks(bag, topic, fields, path))
        if not parts:
            raise ValueError(f"{path}: topic {topic!r} has no messages")
        widths = sorted({v.shape[1] for _, v in parts})
        if len(widths) > 1:
            raise ValueError(f"{path}: the fields give vectors of different lengths across messages ({widths}): "
                             "pick fixed indices, e.g. position[0:7]")
        times = np.concatenate([t for t, _ in parts])
        order = np.argsort(times, kind="stable")
        times, values = times[order], np.concatenate([v for _, v in parts])[order]
        if episode_topic is None:
            return [(times, values, None)]
        markers = np.sort([t for _, t, _ in bag.messages(connections=_connections(bag, episode_topic, path))])
    if markers.size == 0:
        raise ValueError(f"{path}: episode topic {episode_topic!r} has no messages, so no episode starts")
    episode = np.searchsorted(markers, times, side="right") - 1
    return [(times[episode == k], values[episode == k], k) for k in range(len(markers)) if np.any(episode == k)]


def load_rosbag(paths, topic: str, fields=None, labels=None, keyframes=None, episode_topic: str | None = None,
                labelled: bool = False):
    """Demonstrations from ROS 1 / ROS 2 bags, as ``cj.load_csv`` returns them (module docstring).

    paths: a bag (.bag file, ROS 2 bag directory, .mcap or .db3 file), a directory of bags,
        or a list of either. topic: the topic whose messages are the samples, e.g. "/pose".
    fields: a dotted path or a list of them (each giving one or more numbers, concatenated
        into D features); default by message type, ``DEFAULT_FIELDS`` (PoseStamped: position
        x, y, z; JointState: every joint's position; Float64MultiArray: data).
    labels: None, a dict {bag name or episode id: label}, a CSV file (demo_id,label) or
        "names" (the file-name rule). keyframes: None keeps every message; a method name
        ("pauses", "uniform", ...) or a dict of ``cj.keyframes`` arguments keyframes each
        demonstration in the bag's times. episode_topic: a topic whose messages each start
        an episode (one demonstration each). labelled: return ``cj.load_labelled``'s
        LasaKeyframes (successes, failures, their ids, shape = the bags' directory name).
    Returns (Demos with ids, demo_ids (R,) str, labels (R,) int 1 / 0 or None). Raises
    ValueError for an unknown topic (listing the bag's topics and types), a missing field
    (listing the message's fields) or a type without default fields.
    """
    bags = bag_paths(paths)
    sequences, times, ids, names = [], [], [], []
    for path in bags:
        name = bag_name(path)
        for t, values, episode in _read(path, topic, fields, episode_topic):
            sequences.append(values)
            times.append((t - t[0]) / 1e9)
            ids.append(name if episode is None else f"{name}:{episode}")
            names.append(name)
    return finish(sequences, ids, times, keyframes, labels, names=names, source=str(paths) if len(bags) > 1 else str(bags[0]),
                  labelled=labelled, dataset_name=bags[0].parent.name or "rosbags")


def iter_rosbag(path, topic: str, fields=None) -> Iterator[tuple[float, np.ndarray]]:
    """(timestamp in seconds, (D,) float64 vector) of every message on the topic of one bag, in
    time order: a recorded execution replayed into a monitor's stream (``OnlineKeyframes``).

    path: one bag; topic, fields: as in ``load_rosbag``. Reads CHUNK messages at a time.
    """
    bags = bag_paths(path)
    if len(bags) != 1:
        raise ValueError(f"iter_rosbag reads one bag; {path} names {len(bags)}")
    with _Bag(bags[0]) as bag:
        for times, values in _chunks(bag, topic, fields, bags[0]):
            for t, row in zip(times.tolist(), values):
                yield t / 1e9, row

