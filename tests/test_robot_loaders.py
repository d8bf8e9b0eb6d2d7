"""Loaders of the formats robots record, on files written here in the real formats: ROS 1 and
ROS 2 bags (sqlite3, MCAP) through rosbags' writers, a LeRobot dataset through pyarrow, a
robomimic HDF5 file through h5py."""

import ast
import json
from pathlib import Path

import chex
import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.rosbag2 import StoragePlugin, Writer as Ros2Writer
from rosbags.typesys import Stores, get_typestore

import cflow_jax as cj
from cflow_jax.data import robot_files, ros_fields

POSE, JOINTS, ARRAY, TEXT = ("geometry_msgs/msg/PoseStamped", "sensor_msgs/msg/JointState",
                             "std_msgs/msg/Float64MultiArray", "std_msgs/msg/String")
KINDS = ("ros1", "sqlite3", "mcap")
N = 40  # messages per topic, 100 Hz


def positions(n=N, shift=0.0):
    """(n, 3): a reach that pauses at (1, 1, 0.5) for 10 samples halfway."""
    s = np.concatenate([np.linspace(0, 1, 15), np.ones(10), np.linspace(1, 2, n - 25)])
    return np.stack([s + shift, s, 0.5 * np.minimum(s, 1)], axis=1)


def joints(n=N):
    return np.stack([np.arange(n) * 0.1 + j for j in range(7)], axis=1)


class Messages:
    def __init__(self, kind):
        self.ros1 = kind == "ros1"
        self.store = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.LATEST)
        self.types = self.store.types

    def header(self, i, frame="world"):
        fields = {"stamp": self.types["builtin_interfaces/msg/Time"](sec=i // 100, nanosec=(i % 100) * 10_000_000),
                  "frame_id": frame}
        return self.types["std_msgs/msg/Header"](**({"seq": i} if self.ros1 else {}), **fields)

    def pose(self, i, xyz, frame="world"):
        t = self.types
        pose = t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](x=xyz[0], y=xyz[1], z=xyz[2]),
                                           orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))
        return t[POSE](header=self.header(i, frame), pose=pose)

    def joints(self, i, q):
        return self.types[JOINTS](header=self.header(i), name=[f"joint{k}" for k in range(len(q))],
                                  position=np.asarray(q, float), velocity=np.zeros(len(q)), effort=np.zeros(0))

    def array(self, v):
        t = self.types
        dim = t["std_msgs/msg/MultiArrayDimension"](label="values", size=len(v), stride=len(v))
        return t[ARRAY](layout=t["std_msgs/msg/MultiArrayLayout"](dim=[dim], data_offset=0), data=np.asarray(v, float))

    def text(self, s):
        return self.types[TEXT](data=s)

    def serialize(self, message, msgtype):
        return (self.store.serialize_ros1 if self.ros1 else self.store.serialize_cdr)(message, msgtype)


def write_bag(path: Path, kind: str, topics: dict) -> Path:
    """topics: {topic: (msgtype, [(index, message)])}; message i is stamped 1 s + i x 10 ms."""
    m = Messages(kind)
    if kind == "ros1":
        path, writer = path.with_suffix(".bag"), Ros1Writer(path.with_suffix(".bag"))
    else:
        plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
        writer = Ros2Writer(path, version=9, storage_plugin=plugin)
    with writer:
        for topic, (msgtype, messages) in topics.items():
            connection = writer.add_connection(topic, msgtype, typestore=m.store)
            for i, make in messages:
                writer.write(connection, 1_000_000_000 + i * 10_000_000, m.serialize(make(m), msgtype))
    return path


def robot_bag(path, kind, xyz=None, markers=()):
    xyz = positions() if xyz is None else xyz
    q = joints()
    topics = {"/pose": (POSE, [(i, lambda m, i=i: m.pose(i, xyz[i])) for i in range(N)]),
              "/joint_states": (JOINTS, [(i, lambda m, i=i: m.joints(i, q[i])) for i in range(N)]),
              "/command": (ARRAY, [(i, lambda m, i=i: m.array(q[i, :4])) for i in range(N)])}
    if markers:
        topics["/episode"] = (TEXT, [(i, lambda m: m.text("start")) for i in markers])
    return write_bag(path, kind, topics)


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    root = tmp_path_factory.mktemp("bags")
    return {kind: robot_bag(root / f"{kind}_success", kind) for kind in KINDS}


@pytest.mark.parametrize("kind", KINDS)
def test_rosbag_values_round_trip_with_default_and_dotted_fields(bags, kind):
    demos, ids, labels = cj.load_rosbag(bags[kind], "/pose")
    assert ids.tolist() == [f"{kind}_success"] and labels is None and demos.ids.tolist() == ids.tolist()
    chex.assert_shape(demos.x, (1, N, 3))
    np.testing.assert_allclose(demos.to_sequences()[0], positions(), rtol=1e-6)
    q = joints()
    cases = {("/joint_states", None): q, ("/joint_states", "position[3]"): q[:, 3:4],
             ("/joint_states", ("position[-1]", "position[0:2]")): q[:, [6, 0, 1]],
             ("/command", None): q[:, :4], ("/command", "data[1:3]"): q[:, 1:3],
             ("/pose", "pose.position"): positions(), ("/pose", "header.stamp.nanosec"): (np.arange(N) * 1e7)[:, None]}
    for (topic, fields), expected in cases.items():
        seq = cj.load_rosbag(bags[kind], topic, fields=fields)[0].to_sequences()[0]
        np.testing.assert_allclose(seq, expected, rtol=1e-6, err_msg=f"{topic} {fields}")


def test_rosbag_byte_layout_path_agrees_with_deserializing_every_message(tmp_path, monkeypatch):
    frames = ["w" * (1 + i % 3) for i in range(N)]  # string lengths vary: every message is deserialized
    bag = write_bag(tmp_path / "varying", "mcap", {"/pose": (POSE, [(i, lambda m, i=i: m.pose(i, positions()[i], frames[i]))
                                                                     for i in range(N)])})
    calls = []
    monkeypatch.setattr(ros_fields, "deserialized_values",
                        lambda *a, f=ros_fields.deserialized_values: calls.append(1) or f(*a))
    np.testing.assert_allclose(cj.load_rosbag(bag, "/pose")[0].to_sequences()[0], positions(), rtol=1e-6)
    assert calls  # the general path ran
    calls.clear()
    fixed = write_bag(tmp_path / "fixed", "mcap", {"/pose": (POSE, [(i, lambda m, i=i: m.pose(i, positions()[i])) for i in range(N)])})
    np.testing.assert_allclose(cj.load_rosbag(fixed, "/pose")[0].to_sequences()[0], positions(), rtol=1e-6)
    assert not calls  # constant layout: numpy views of the bytes


def test_rosbag_directory_labels_and_keyframes(tmp_path):
    names = {"demo_a_success": 0.0, "demo_b_fail": 0.3, "demo_c_success": 0.6}
    for (name, shift), kind in zip(names.items(), KINDS):
        robot_bag(tmp_path / name, kind, positions(shift=shift))
    demos, ids, labels = cj.load_rosbag(tmp_path, "/pose", labels="names")
    assert ids.tolist() == list(names) and labels.tolist() == [1, 0, 1]
    (tmp_path / "labels.csv").write_text("demo_id,label\ndemo_a_success,failure\ndemo_b_fail,success\ndemo_c_success,1\n")
    assert cj.load_rosbag(tmp_path, "/pose", labels=tmp_path / "labels.csv")[2].tolist() == [0, 1, 1]
    assert cj.load_rosbag(tmp_path, "/pose", labels={"demo_a_success": 1, "demo_b_fail": "no", "demo_c_success": True})[2].tolist() == [1, 0, 1]
    demos, _, _ = cj.load_rosbag(tmp_path, "/pose", keyframes="pauses")
    for seq, shift in zip(demos.to_sequences(), names.values()):  # start, the pause at s = 1, end
        np.testing.assert_allclose(seq, positions(shift=shift)[[0, 19, -1]], atol=1e-6)
    uniform, _, _ = cj.load_rosbag(tmp_path, "/pose", keyframes={"method": "uniform", "num_keyframes": 5})
    chex.assert_shape(uniform.x, (3, 5, 3))
    data = cj.load_rosbag(tmp_path, "/pose", labels="names", keyframes="arc_length", labelled=True)
    assert data.success_ids.tolist() == ["demo_a_success", "demo_c_success"] and data.near_miss_ids.tolist() == ["demo_b_fail"]
    assert data.shape == tmp_path.name
    with pytest.raises(ValueError, match="no label for \\['demo_c_success'\\]"):
        cj.load_rosbag(tmp_path, "/pose", labels={"demo_a_success": 1, "demo_b_fail": 0})


def test_rosbag_episodes_split_a_bag_at_marker_messages(tmp_path):
    bag = robot_bag(tmp_path / "session", "sqlite3", markers=(5, 20))
    demos, ids, labels = cj.load_rosbag(bag, "/pose", episode_topic="/episode", labels={"session:0": 1, "session": 0})
    assert ids.tolist() == ["session:0", "session:1"] and labels.tolist() == [1, 0]
    np.testing.assert_allclose(demos.to_sequences()[0], positions()[5:20], rtol=1e-6)
    np.testing.assert_allclose(demos.to_sequences()[1], positions()[20:], rtol=1e-6)


@pytest.mark.parametrize("kind", ("ros1", "mcap"))
def test_iter_rosbag_replays_every_message_with_its_time(bags, kind):
    replay = list(cj.iter_rosbag(bags[kind], "/joint_states", fields="position[0:2]"))
    assert len(replay) == N
    np.testing.assert_allclose([t for t, _ in replay], 1.0 + np.arange(N) * 0.01)
    np.testing.assert_allclose(np.stack([v for _, v in replay]), joints()[:, :2])


def test_rosbag_errors_list_what_the_bag_holds(bags, tmp_path):
    with pytest.raises(ValueError, match=r"no topic '/camera'; it holds: /command \(std_msgs/msg/Float64MultiArray, 40 "
                                         r"messages\); /joint_states \(sensor_msgs/msg/JointState.*/pose \(geometry_msgs/msg/PoseStamped"):
        cj.load_rosbag(bags["mcap"], "/camera")
    with pytest.raises(ValueError, match=r"(?s)no field 'orientaton'.*its fields are:\n  header.seq: uint32.*pose.orientation.w: float64"):
        cj.load_rosbag(bags["ros1"], "/pose", fields="pose.orientaton.w")
    with pytest.raises(ValueError, match=r"field .name. is a string\[\], not numeric"):
        cj.load_rosbag(bags["sqlite3"], "/joint_states", fields="name")
    with pytest.raises(ValueError, match="'header' is a std_msgs/msg/Header, not an array"):
        cj.load_rosbag(bags["sqlite3"], "/pose", fields="header[0]")
    text = write_bag(tmp_path / "text", "mcap", {"/log": (TEXT, [(0, lambda m: m.text("hi"))])})
    with pytest.raises(ValueError, match="(?s)no default fields for std_msgs/msg/String.*data: string"):
        cj.load_rosbag(text, "/log")
    with pytest.raises(FileNotFoundError, match="no such bag"):
        cj.load_rosbag(tmp_path / "missing", "/pose")
    with pytest.raises(ValueError, match="cannot tell a label from the name 'mcap_x'"):
        robot_files.label_from_name("mcap_x")


def test_readers_are_optional_and_their_import_error_names_the_extra(monkeypatch):
    for module in ("rosbag", "lerobot", "robomimic", "ros_fields", "robot_files", "keyframes"):
        tree = ast.parse((Path(cj.__file__).parent / "data" / f"{module}.py").read_text())
        top = [a.name.split(".")[0] for node in tree.body if isinstance(node, ast.Import) for a in node.names]
        top += [node.module.split(".")[0] for node in tree.body if isinstance(node, ast.ImportFrom) and node.module]
        assert not {"rosbags", "pyarrow", "h5py", "jax"} & set(top), module
    monkeypatch.setitem(__import__("sys").modules, "h5py", None)
    with pytest.raises(ImportError, match=r"pip install 'cflow_jax\[hdf5\]'"):
        cj.load_robomimic("any.hdf5")
    with pytest.raises(ImportError, match=r"pip install 'cflow_jax\[ros\]'"):
        robot_files.require("rosbags_not_installed", "ros", "rosbags")


# ----------------------------------------------------------------------------- LeRobot


def write_lerobot(root: Path, lengths=(12, 9, 15), chunks_size=2, per_episode=True) -> Path:
    rng = np.random.default_rng(0)
    features = {"observation.state": {"dtype": "float32", "shape": [6], "names": None},
                "action": {"dtype": "float32", "shape": [2], "names": None},
                "next.success": {"dtype": "bool", "shape": [1], "names": None},
                "observation.images.top": {"dtype": "video", "shape": [96, 96, 3], "names": None},
                **{k: {"dtype": "int64", "shape": [1], "names": None} for k in ("episode_index", "frame_index")},
                "timestamp": {"dtype": "float32", "shape": [1], "names": None}}
    template = ("data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet" if per_episode
                else "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet")
    (root / "meta").mkdir(parents=True)
    info = {"codebase_version": "v2.1", "fps": 10, "chunks_size": chunks_size, "total_episodes": len(lengths),
            "data_path": template, "features": features}
    (root / "meta" / "info.json").write_text(json.dumps(info))
    (root / "meta" / "episodes.jsonl").write_text(
        "".join(json.dumps({"episode_index": e, "tasks": ["reach"], "length": n}) + "\n" for e, n in enumerate(lengths)))
    states, tables = {}, []
    for e, n in enumerate(lengths):
        states[e] = rng.normal(size=(n, 6)).astype(np.float32)
        order = rng.permutation(n)  # rows out of frame order: the loader sorts them
        tables.append(pa.table({
            "observation.state": pa.array(list(states[e][order]), type=pa.list_(pa.float32())),
            "action": pa.array(list(states[e][order, :2] * 2), type=pa.list_(pa.float32(), 2)),
            "next.success": pa.array((order == n - 1) & (e != 1)),
            "timestamp": pa.array(order / 10.0, type=pa.float32()),
            "frame_index": pa.array(order, type=pa.int64()), "episode_index": pa.array([e] * n, type=pa.int64())}))
        if per_episode:
            path = root / template.format(episode_chunk=e // chunks_size, episode_index=e)
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(tables[-1], path)
    if not per_episode:
        (root / "data" / "chunk-000").mkdir(parents=True)
        pq.write_table(pa.concat_tables(tables), root / "data" / "chunk-000" / "file-000.parquet")
    return states


@pytest.mark.parametrize("per_episode", (True, False))
def test_lerobot_episodes_features_labels_and_keyframes(tmp_path, per_episode):
    states = write_lerobot(tmp_path, per_episode=per_episode)
    assert (tmp_path / "data" / "chunk-001").is_dir() == per_episode  # episode 2 lies in the second chunk
    demos, ids, labels = cj.load_lerobot(tmp_path)
    assert ids.tolist() == [0, 1, 2] and labels is None and demos.ids.tolist() == [0, 1, 2]
    for seq, e in zip(demos.to_sequences(), ids):
        np.testing.assert_allclose(seq, states[e], rtol=1e-6)
    demos, ids, labels = cj.load_lerobot(tmp_path, features=["observation.state", "action", "timestamp"],
                                         labels="next.success", episodes=[2, 1])
    assert ids.tolist() == [2, 1] and labels.tolist() == [1, 0]
    chex.assert_shape(demos.x, (2, 15, 9))
    np.testing.assert_allclose(demos.to_sequences()[1][:, 6:8], states[1][:, :2] * 2, rtol=1e-6)
    np.testing.assert_allclose(demos.to_sequences()[1][:, 8], np.arange(9) / 10, rtol=1e-6)
    kf, _, _ = cj.load_lerobot(tmp_path, keyframes={"method": "uniform", "num_keyframes": 4}, labels={0: 1, 1: 0, 2: 1})
    chex.assert_shape(kf.x, (3, 4, 6))
    np.testing.assert_allclose(kf.to_sequences()[0][[0, -1]], states[0][[0, -1]], rtol=1e-6)
    data = cj.load_lerobot(tmp_path, labels="next.success", labelled=True)
    assert data.success_ids.tolist() == [0, 2] and data.near_miss_ids.tolist() == [1] and data.shape == tmp_path.name


def test_lerobot_errors_name_the_features(tmp_path):
    write_lerobot(tmp_path)
    with pytest.raises(ValueError, match=r"no feature 'observation.joints'; the dataset has: observation.state \(float32, shape \[6\]\)"):
        cj.load_lerobot(tmp_path, features="observation.joints")
    with pytest.raises(ValueError, match="'observation.images.top' is a video, not numeric"):
        cj.load_lerobot(tmp_path, features="observation.images.top")
    with pytest.raises(ValueError, match=r"no episodes \[7\]; it has episodes 0..2"):
        cj.load_lerobot(tmp_path, episodes=[7])
    with pytest.raises(ValueError, match="not a LeRobot dataset"):
        cj.load_lerobot(tmp_path / "meta")


# ----------------------------------------------------------------------------- robomimic


def write_robomimic(path: Path, lengths=(20, 14, 17, 11), success=("demo_0", "demo_10", "demo_2")):
    rng = np.random.default_rng(1)
    names = [f"demo_{i}" for i in (0, 1, 2, 10)]  # demo_10 sorts after demo_2
    out = {}
    with h5py.File(path, "w") as f:
        for name, n in zip(names, lengths):
            group = f.create_group(f"data/{name}")
            group.attrs["num_samples"] = n
            out[name] = {"robot0_eef_pos": rng.normal(size=(n, 3)), "robot0_gripper_qpos": rng.normal(size=(n, 2)),
                         "actions": rng.normal(size=(n, 7))}
            for key in ("robot0_eef_pos", "robot0_gripper_qpos"):
                group.create_dataset(f"obs/{key}", data=out[name][key])
            group.create_dataset("actions", data=out[name]["actions"])
        f.create_dataset("mask/train", data=np.array([b"demo_0", b"demo_2", b"demo_10"]))
        f.create_dataset("mask/valid", data=np.array([b"demo_1"]))
        f.create_dataset("mask/success", data=np.array([s.encode() for s in success]))
    return out


def test_robomimic_demos_obs_keys_masks_and_keyframes(tmp_path):
    path = tmp_path / "lift_ph.hdf5"
    arrays = write_robomimic(path)
    demos, ids, labels = cj.load_robomimic(path)
    assert ids.tolist() == ["demo_0", "demo_1", "demo_2", "demo_10"] and labels.tolist() == [1, 0, 1, 1]
    for seq, name in zip(demos.to_sequences(), ids):
        np.testing.assert_allclose(seq, arrays[name]["robot0_eef_pos"], rtol=1e-6)
    demos, ids, labels = cj.load_robomimic(path, obs_keys=("robot0_eef_pos", "robot0_gripper_qpos", "actions"), split="valid")
    assert ids.tolist() == ["demo_1"] and labels.tolist() == [0]
    np.testing.assert_allclose(demos.to_sequences()[0][:, 5:], arrays["demo_1"]["actions"], rtol=1e-6)
    kf, ids, _ = cj.load_robomimic(path, keyframes={"method": "arc_length", "num_keyframes": 6}, split="train")
    chex.assert_shape(kf.x, (3, 6, 3))
    data = cj.load_robomimic(path, labelled=True)
    assert data.success_ids.tolist() == ["demo_0", "demo_2", "demo_10"] and data.shape == "lift_ph"
    assert cj.load_robomimic(path, labels={"demo_0": 0, "demo_1": 1, "demo_2": 0, "demo_10": 0})[2].tolist() == [0, 1, 0, 0]


def test_robomimic_errors_list_keys_and_masks(tmp_path):
    path = tmp_path / "can.hdf5"
    write_robomimic(path)
    with pytest.raises(ValueError, match=r"no observation 'object'; its obs keys are \['robot0_eef_pos', 'robot0_gripper_qpos'\]"):
        cj.load_robomimic(path, obs_keys="object")
    with pytest.raises(ValueError, match=r"no mask 'test'; its masks are \['success', 'train', 'valid'\]"):
        cj.load_robomimic(path, split="test")
