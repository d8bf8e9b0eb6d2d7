# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.8
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 05 · From a ROS 2 bag to a monitor
#
# A robot records trajectories, not keyframes. This notebook
#
# 1. writes ROS 2 bags (MCAP) of a simulated arm's end-effector poses, `geometry_msgs/PoseStamped`
#    at 100 Hz: reaches that pause at a waypoint and end at the goal (successes) or stop short
#    (failures), the outcome in each bag's name (stand-ins for your recordings),
# 2. loads them with `cj.load_rosbag`, keyframed where the motion pauses (`keyframes="pauses"`),
# 3. fits a Gaussian HMM on the successes and a cross-fitted monitor on successes against failures,
# 4. judges new bags, and replays one through the monitor's stream message by message, as a ROS
#    subscriber's callback would (`cj.iter_rosbag` + `cj.OnlineKeyframes` + `mon.stream()`), and
# 5. does the same fit with scikit-learn's conventions (`cflow_jax.sklearn.SkillMonitor`).
#
# It needs the `ros` and `sklearn` extras (`pip install 'cflow_jax[ros,sklearn]'`); no ROS install.

# %%
# Colab / hosted notebooks: install cflow_jax if it is not importable (a no-op otherwise).
import importlib.util, pathlib, sys

if importlib.util.find_spec("cflow_jax") is None:
    repo = next((p for p in (pathlib.Path.cwd(), *pathlib.Path.cwd().parents)
                 if (p / "pyproject.toml").exists() and (p / "cflow_jax").is_dir()), None)
    if repo is not None:
        # %pip install -q -e {repo}[ros,sklearn]
        sys.path.insert(0, str(repo))  # the editable install is seen only after a restart
    else:
        print("cflow_jax is not installed: clone its repository, run `pip install -e '.[ros,sklearn]'` "
              "in it, then restart the kernel.")

# %%
# %matplotlib inline
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

import cflow_jax as cj

print("cflow_jax", cj.__version__)

# %% [markdown]
# ## 1. Bags of end-effector poses
#
# Each reach goes from the start to a waypoint, pauses there for 0.3 s, and goes on to the goal
# (a success) or stops at 75 % of the way (a failure). Each bag is one execution.

# %%
rng = np.random.default_rng(0)
GOAL, WAYPOINT = np.array([0.5, 0.3, 0.2]), np.array([0.25, 0.35, 0.4])


def reach(fraction=1.0):
    """(T, 3) positions at 100 Hz: start -> waypoint, a pause, -> fraction of the way to the goal."""
    start = rng.normal(0.0, 0.01, 3)
    way = WAYPOINT + rng.normal(0, 0.01, 3)
    end = way + fraction * (GOAL + rng.normal(0, 0.005, 3) - way)
    s = lambda n: (1 - np.cos(np.linspace(0, np.pi, n)))[:, None] / 2  # smooth start and stop
    return np.vstack([start + s(60) * (way - start), np.repeat(way[None], 30, 0), way + s(60) * (end - way)])


def write_pose_bag(path, positions):
    """A ROS 2 bag (MCAP) of PoseStamped messages on /ee_pose, one per row of positions."""
    store = get_typestore(Stores.LATEST)
    T = store.types
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection("/ee_pose", "geometry_msgs/msg/PoseStamped", typestore=store)
        for i, (x, y, z) in enumerate(positions):
            ns = 1_000_000_000 + i * 10_000_000
            header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9), frame_id="base")
            pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=x, y=y, z=z),
                                               orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))
            writer.write(conn, ns, store.serialize_cdr(T["geometry_msgs/msg/PoseStamped"](header=header, pose=pose),
                                                       "geometry_msgs/msg/PoseStamped"))


root = Path(tempfile.mkdtemp())
for split, count in (("train", 12), ("test", 6)):
    (root / split).mkdir()
    for i in range(count):
        outcome = "success" if i % 2 == 0 else "failure"
        write_pose_bag(root / split / f"{outcome}_{i:02d}", reach(1.0 if outcome == "success" else 0.75))
print(sorted(p.name for p in (root / "train").iterdir()))

# %% [markdown]
# ## 2. Load and keyframe
#
# `cj.load_rosbag` reads every bag (ROS 1 `.bag` files and ROS 2 directories alike), takes the
# message type's own fields (a PoseStamped: `pose.position.x, y, z`; `fields=` names others,
# e.g. `position[0:7]` of a JointState), keyframes each execution where the motion pauses (the
# start, the waypoint, the end) and, with `labels="names"`, reads the label from the bag's name

# %%
train, train_ids, train_labels = cj.load_rosbag(root / "train", "/ee_pose", keyframes="pauses", labels="names")
test, test_ids, test_labels = cj.load_rosbag(root / "test", "/ee_pose", keyframes="pauses", labels="names")
print(f"{len(train)} training executions, {np.asarray(train.lengths).tolist()} keyframes each; labels {train_labels.tolist()}")
print("the first success's keyframes:\n", np.round(train.to_sequences()[0], 3))

# %% [markdown]
# ## 3. A goal model and a monitor

# %%
success = train_labels == 1
model = cj.fit(cj.GaussianHMMConfig(num_states=3), train[np.flatnonzero(success)], key=0)
mon = cj.fit_monitor(model, train[np.flatnonzero(success)], train[np.flatnonzero(~success)])
print(f"evidence: {mon.feature_choice}")
p = mon.predict_proba(test)
for name, label, prob in zip(test_ids.tolist(), test_labels.tolist(), p):
    print(f"{name:12s} label {label}  p(success) {prob:.2f}")
print(f"macro-F1 on the test bags: {cj.metrics.macro_f1(test_labels == 1, mon.predict(test)):.2f}")

# %% [markdown]
# ## 4. Replaying a bag as a robot would stream it
#
# In a ROS node, the subscriber's callback pushes each pose into an online keyframe selector and
# steps the monitor's stream on every keyframe. Here the same lines run on a recorded bag
# (`cflow-jax monitor --monitor DIR --stream --bag PATH --topic /ee_pose` does this from the shell).

# %%
def replay(bag):
    selector, stream = cj.OnlineKeyframes("pauses"), mon.stream()
    times, verdicts = [], []
    for t, sample in cj.iter_rosbag(bag, "/ee_pose"):  # in a robot: def on_pose(msg): ...
        keyframe = selector.push(sample, t)
        if keyframe is not None:
            times.append(t), verdicts.append(stream.step(keyframe).p_success)
    last = selector.finish()
    if last is not None:
        times.append(t), verdicts.append(stream.step(last).p_success)
    return np.array(times) - times[0], np.array(verdicts)


fig, ax = plt.subplots(figsize=(6, 3))
for name in ("success_00", "failure_01"):
    t, v = replay(root / "test" / name)
    ax.step(t, v, where="post", marker="o", label=name)
    print(f"{name}: p(success) after each keyframe {np.round(v, 2).tolist()}")
ax.set(xlabel="time in the execution (s)", ylabel="p(success)", ylim=(-0.05, 1.05), title="a bag replayed keyframe by keyframe")
ax.legend()
plt.show()

# %% [markdown]
# ## 5. The same with scikit-learn's conventions
#
# `SkillMonitor` is `cj.fit` + `cj.fit_monitor` behind `fit` / `predict_proba` (n, 2), so that
# `cross_val_score` and `GridSearchCV` work (here: folds that keep each bag on one side).

# %%
from sklearn.model_selection import GroupKFold, cross_val_score

from cflow_jax.sklearn import SkillMonitor

X, y = train.with_ids(train_ids), train_labels
scores = cross_val_score(SkillMonitor(num_states=3), X, y, groups=train_ids, cv=GroupKFold(2), scoring="f1_macro")
print("cross-validated macro-F1:", np.round(scores, 2).tolist())
est = SkillMonitor(num_states=3).fit(X, y)
print(f"p(failure), p(success) of {test_ids[0]}:", np.round(est.predict_proba(test[:1]), 2).tolist())
