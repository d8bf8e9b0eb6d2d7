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
# # 00 · Your own data: from a CSV of demonstrations to a monitor
#
# This notebook starts where you do: with your own recordings of a skill, some successful and
# some not. It
#
# 1. writes a small CSV of 2-D demonstrations with a demo id and a label per sequence (stand-ins
#    for yours: replace this step by your own file),
# 2. reads it back with `cj.load_csv`,
# 3. fits a Gaussian HMM, the goal model, on the successful demonstrations,
# 4. fits a monitor on successes against failures, **cross-fitted** with the demo ids as groups,
# 5. judges new executions with a calibrated probability, all at once and keyframe by keyframe as a
#    robot would stream them (`mon.stream()`), and
# 6. saves the monitor and loads it back.
#
# Everything runs on a CPU in well under a minute.

# %%
# Colab / hosted notebooks: install cflow_jax if it is not importable (a no-op otherwise).
import importlib.util, pathlib, sys

if importlib.util.find_spec("cflow_jax") is None:
    repo = next((p for p in (pathlib.Path.cwd(), *pathlib.Path.cwd().parents)
                 if (p / "pyproject.toml").exists() and (p / "cflow_jax").is_dir()), None)
    if repo is not None:
        # %pip install -q -e {repo}
        sys.path.insert(0, str(repo))  # the editable install is seen only after a restart
    else:
        print("cflow_jax is not installed: clone its repository, run `pip install -e .` "
              "in it (or upload it and `%pip install -e /path/to/repo`), then restart the kernel.")

# %%
# %matplotlib inline
import os, tempfile

import matplotlib.pyplot as plt
import numpy as np

import cflow_jax as cj
from cflow_jax import plots

print("cflow_jax", cj.__version__)

# %% [markdown]
# ## 1. A CSV of demonstrations
#
# Each demonstration is a short sequence of **keyframes**, here 2-D positions of a reach that passes
# two waypoints on its way from (-4, -0.5) to the goal at the origin, recorded at 5 to 8 instants
# (always the first and the last). A success ends at the goal; a failure either **stops short** (cut at
# 55-75 % of the path) or **ends beside the goal** (its last stretch drifts 0.8 away).
#
# The file has one row per keyframe: `demo_id` (one per demonstration: numbers or names), `keyframe`
# (its index), the feature columns and `label` (1 = success, 0 = failure). `cj.save_csv` writes
# that layout; any CSV with these columns will do.

# %%
rng = np.random.default_rng(0)
waypoints = np.array([[-4.0, -0.5], [-3.0, 1.5], [-1.0, 2.0], [0.0, 0.0]])


def demonstration(kind):
    """One execution of the reach: 5 to 8 keyframes at random instants, first and last included."""
    n = rng.integers(5, 9)
    end = rng.uniform(0.55, 0.75) if kind == "stops short" else 1.0
    inner = (np.arange(n - 2) + rng.uniform(0, 1, n - 2)) / (n - 2)  # one instant in each stretch
    u = np.r_[0.0, inner * end, end]  # the phase of each keyframe
    s = u * (len(waypoints) - 1)
    x = np.stack([np.interp(s, np.arange(len(waypoints)), waypoints[:, j]) for j in range(2)], -1)
    x += np.sin(np.pi * u)[:, None] * rng.normal(0, 0.1, 2)  # each execution takes its own path
    if kind == "beside the goal":
        x += np.clip((u - 0.6) / 0.4, 0, 1)[:, None] * [0.0, -0.8]
    return x + rng.normal(0, 0.05, x.shape)


kinds = ["success"] * 16 + ["stops short"] * 8 + ["beside the goal"] * 8
sequences = [demonstration(kind) for kind in kinds]
folder = tempfile.mkdtemp()
path = os.path.join(folder, "my_demos.csv")
cj.save_csv(sequences, path, labels=[int(k == "success") for k in kinds],
            demo_ids=[f"run{r:02d}" for r in range(len(kinds))], feature_names=["x", "y"])
with open(path) as f:
    print("".join(f.readlines()[:8]), "...")

# %% [markdown]
# ## 2. Read it back
#
# `cj.load_csv` returns the sequences as a `cj.Demos` batch (padded to the longest sequence, with a
# `lengths` vector), the `demo_id` of every sequence and its label. (Arrays you already hold need
# no file: `cj.Demos.from_sequences([x1, x2, ...])`, each `(T_i, D)`.)

# %%
demos, demo_ids, labels = cj.load_csv(path)
print(demos, "| successes:", int(labels.sum()), "| failures:", int((labels == 0).sum()))

# %% [markdown]
# We keep 6 successful and 6 failed demonstrations aside as *new executions* and train on the
# other 20 (10 successful, 10 failed).

# %%
is_new = np.isin(np.arange(len(demos)), np.r_[10:16, 21:24, 29:32])
ok = labels == 1
train_pos, train_neg = np.flatnonzero(ok & ~is_new), np.flatnonzero(~ok & ~is_new)
new_pos, new_neg = np.flatnonzero(ok & is_new), np.flatnonzero(~ok & is_new)
print(f"train: {len(train_pos)} successes and {len(train_neg)} failures; "
      f"new: {len(new_pos)} successes and {len(new_neg)} failures")

fig, ax = plt.subplots(figsize=(6, 3.6))
for idx, color, label in ((train_pos, "C0", "training successes"), (train_neg, "C3", "training failures")):
    plots.keyframe_sequences(ax, demos[idx], "o-", ms=3, lw=0.8, color=color, alpha=0.5)
    ax.plot([], [], "o-", color=color, label=label)
ax.plot(0, 0, "k*", ms=14, label="goal")
ax.set_xlabel("x"); ax.set_ylabel("y"); ax.legend(fontsize=8); ax.set_title("your demonstrations")
plt.show()

# %% [markdown]
# ## 3. A goal model of the successes
#
# `cj.fit` runs EM on the successful sequences only; a Gaussian HMM with K hidden states is the fast,
# safe default (the C-FlowHMM, `cj.CFlowHMMConfig`, monitors as well on the measured data and models
# the density better; see the README's "Which model to pick"). The model standardises your data
# itself, so every function takes it in your units.

# %%
model = cj.fit(cj.GaussianHMMConfig(num_states=4), demos[train_pos], key=0)
print(f"{int(model.info.iterations)} EM iterations, converged: {bool(model.info.converged)}")
print("state means (your units):\n", np.round(cj.emission_parameters(model)["means"], 2))

# %% [markdown]
# ## 4. A cross-fitted monitor, with the demo ids as groups
#
# `cj.fit_monitor(model, successes, failures, groups=(success_ids, failure_ids))` fits a classifier
# on the model's features of the training successes against the training failures. With `groups`
# (the demonstration of every sequence: here each sequence is its own) it **cross-fits**: each
# demonstration is scored by a model refitted without it, so the classifier learns from the kind of scores a new execution gets,
# not from the over-confident scores of the model's own training data. It **chooses its evidence**
# on those folds (`mon.feature_choice`): "contrast" (the thesis' two features, the goal scored
# coordinate by coordinate, and the log-likelihood ratio of the execution under the goal model
# against a *negative model*, the same kind fitted on the failures) unless another set (the goal
# under the model's own density, time-warped distances to the training executions, ...) is
# clearly better there. Its verdict also asks that an execution be typical of the training
# successes (`mon.p_value` >= 0.05), so that a failure subtler than the training ones is not let
# through; its probability is calibrated on training executions its rule did not see.

# %%
mon = cj.fit_monitor(model, demos[train_pos], demos[train_neg], groups=(demo_ids[train_pos], demo_ids[train_neg]), key=0)
print(f"evidence: {mon.feature_choice}")
print(f"{mon.info.num_refits} refits (one per training success)")

new = demos[np.r_[new_pos, new_neg]]
y_new = np.r_[np.ones(len(new_pos), bool), np.zeros(len(new_neg), bool)]
verdicts = np.asarray(mon.predict(new))  # predict_proba >= 0.5
print("verdicts on the new executions (1 = success):", verdicts.astype(int))
print("p(success):", np.round(np.asarray(mon.predict_proba(new)), 2))
print(f"macro-F1 on the new executions: {cj.metrics.macro_f1(y_new, verdicts):.3f}")

# %% [markdown]
# Every new failure comes out below 1/2; one of the six new successes falls on the wrong side
# (0.2). Ten training demonstrations of each kind leave the boundary loose: more demonstrations,
# or several keyframe sequences per demonstration (a `group` column names the demonstration of
# each), tighten it.

# %% [markdown]
# ## 5. Keyframe by keyframe, as the robot moves
#
# `stream = mon.stream()` judges one execution keyframe by keyframe: `stream.step(x_t)` returns
# `p_success` (the probability of a success if the execution ended here: low until it reaches the
# goal), `alarm` (the execution has left the success path: set below the worst training success, it
# latches) and `belief` (the filtered hidden state). `stream.reset()` starts the next execution.
# `cj.monitor_online(mon, demos)` gives the same numbers for whole executions at once (one forward
# pass), with `settled_alarm`, the keyframe from which the verdict never recovers.

# %%
accepted = new_pos[verdicts[: len(new_pos)]]  # the new successes the monitor calls successes
pair = demos[[accepted[0], new_neg[-1]]]  # one of them, and a new failure that ends beside the goal
stream = mon.stream()
for name, execution in zip(("new success", "new failure"), pair.to_sequences()):
    stream.reset()
    steps = [stream.step(x_t) for x_t in execution]
    print(f"{name:12s} p_success", [round(s.p_success, 2) for s in steps], "alarm", [int(s.alarm) for s in steps])
online = cj.monitor_online(mon, pair)
print("settled alarm:", np.asarray(online.settled_alarm), "| final verdict:", np.asarray(online.final_success))

fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
plots.online_executions(axes[0], pair, online)
axes[0].set_title("two new executions")
plots.online_decisions(axes[1], pair, online, title="the monitor's verdict after every keyframe",
                       labels=(("new success", "C0"), ("new failure", "C3")))
plt.show()

# %% [markdown]
# ## 6. Save and load
#
# `cj.save(mon, path)` writes the monitor with its model and fold models; `cj.load(path)` brings it
# back without being told what it is.

# %%
saved = cj.save(mon, os.path.join(folder, "my_monitor"))
restored = cj.load(saved)
print("same verdicts after loading:", bool(np.array_equal(np.asarray(restored.predict(new)), verdicts)))

# %% [markdown]
# The same on the command line, from the CSV: `cflow-jax fit --data my_demos.csv --model hmm
# --num-states 4 --out runs/m` fits on the label-1 rows, and `cflow-jax monitor --model runs/m
# --train my_demos.csv --test new.csv --save runs/mon` cross-fits by `demo_id` (or by a `group`
# column, when several sequences come from one demonstration) and classifies the test file ([the command line](../docs/cli.md)).
