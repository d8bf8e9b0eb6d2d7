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
# # 02 · Monitoring executions: success or near-miss?
#
# A **goal model** is an HMM of *successful* executions. To monitor a new execution x₁..x_T we compute
# two features under it (thesis 3.3, 4.4.2):
#
# * f₁ = log p(x₁..x_T) / T — the forward log-likelihood per keyframe ("does it look like the skill?");
# * f₂ = log Σₖ p(s_T = k | x) end_k — the log terminal probability ("did it end where the skill ends?");
#
# and a classifier fitted on training successes vs training negatives labels it:
#
# * `features="1d"`: a threshold on f₁ + f₂;
# * `features="2d"`: a linear (logistic-regression) classifier on (f₁, f₂).
#
# Negatives are either **near-miss** (NM) demonstrations, or — when no failures were recorded — the
# **time-reversed** successes, the thesis' stand-in. This notebook compares these choices on held-out
# data, draws the decision boundaries, shows the cross-fitted monitor, and monitors an execution online,
# keyframe by keyframe.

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
import os, time, warnings

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Markdown, display

import cflow_jax as cj
from cflow_jax import plots

print("cflow_jax", cj.__version__, "| jax", jax.__version__, "| devices:", jax.devices())


# %% [markdown]
# ## Data and goal models
#
# One LASA shape, split by demonstration (2 of 7 train). Both models are fitted on the training
# **successes only**; near-misses are never used to fit the HMM, only (optionally) the classifier.

# %%
key = jax.random.PRNGKey(0)
data = cj.datasets.lasa_keyframes("Angle", key)
train, test = cj.datasets.train_test_split(data, jax.random.PRNGKey(1))

K = 5
t0 = time.perf_counter()
models = {
    "Gaussian HMM": cj.fit(cj.GaussianHMMConfig(num_states=K), train.success, key=key),
    "C-FlowHMM": cj.fit(cj.CFlowHMMConfig(num_states=K), train.success, key=key),
}
print(f"fitted both goal models in {time.perf_counter() - t0:.1f} s")
print(f"train: {len(train.success)} success + {len(train.near_miss)} NM sequences; "
      f"test: {len(test.success)} + {len(test.near_miss)}")

# %% [markdown]
# ## The two features
#
# `cj.monitor_features(model, demos)` → (R, 2) = (f₁, f₂). We score six groups at once: train/test ×
# success / near-miss / reversed success. (f₂ is floored at log of the smallest float, about −87 in
# float32, so a sequence the model thinks cannot end there does not give −∞.)

# %%
groups = {
    "success": (train.success, test.success),
    "near-miss": (train.near_miss, test.near_miss),
    "reversed": (train.success.reversed(), test.success.reversed()),
}
def all_features(model):
    """{(group, split): (R, 2) features}.

    Batches have the shapes that fit_monitor (12 training sequences) and predict (60 test
    sequences) use below, so JAX compiles each scoring program only once per model.
    """
    out = {(name, "train"): np.asarray(cj.monitor_features(model, demos[0])) for name, demos in groups.items()}
    n = len(test.success)
    a = np.asarray(cj.monitor_features(model, test.success.concatenate(test.near_miss)))
    b = np.asarray(cj.monitor_features(model, test.success.reversed().concatenate(test.near_miss)))
    out["success", "test"], out["near-miss", "test"], out["reversed", "test"] = a[:n], a[n:], b[:n]
    return out

features = {name: all_features(m) for name, m in models.items()}

fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
for ax, (name, feats) in zip(axes, features.items()):
    plots.feature_scatter(ax, feats, name)
axes[1].legend(fontsize=7, ncol=2)
plt.show()

# %% [markdown]
# Squares with black edges are training sequences, dots are test sequences. Successes sit at the top:
# they end in the model's end state (f₂ ≈ 0). Near-misses stop in an earlier state, whose end
# probability is tiny, so they separate along **f₂**; keyframe by keyframe they are about as likely as
# successes — they *are* the start of a successful motion. Reversed successes start at the goal and
# move away from it: a wrong last state and (mostly) unlikely keyframes.
#
# Look at f₁ of the successes: the **training** successes (the model's own data) score much higher than
# the **test** successes, far more so for the flexible C-FlowHMM than for the Gaussian HMM. A classifier
# fitted on training features learns "a success has f₁ ≈ training level" — and then rejects new
# successes. Keep this in mind for the table below.
#
# ## Fitting monitors: 1-D vs 2-D, reversed vs near-miss negatives
#
# `cj.fit_monitor(model, positives, negatives, features=...)` fits the classifier; `negatives` is a
# `Demos` batch or `"reversed"`. `mon.predict(model, demos)` returns True for predicted successes. We
# score every combination by the **macro-F1** on the held-out successes and near-misses
# (`cj.metrics.macro_f1`).

# %%
test_batch = test.success.concatenate(test.near_miss)
y_true = np.r_[np.ones(len(test.success), bool), np.zeros(len(test.near_miss), bool)]
negative_kinds = {"reversed": "reversed", "near-miss": train.near_miss}

monitors, f1 = {}, {}
with warnings.catch_warnings(record=True) as caught:  # the reversed-negatives monitors warn: printed once below
    warnings.simplefilter("always", UserWarning)
    for name, model in models.items():
        for feat in ("1d", "2d"):
            for neg_name, negatives in negative_kinds.items():
                # in-sample, as in the thesis (LASA's Demos carry their demonstration ids, so a
                # cross-fitted monitor, below, would otherwise be the default)
                mon = cj.fit_monitor(model, train.success, negatives, features=feat, cross_fit=False)
                y_pred = np.asarray(mon.predict(model, test_batch))
                monitors[name, feat, neg_name] = mon
                f1[name, feat, neg_name] = cj.metrics.macro_f1(y_true, y_pred)
print("warning:", *sorted({str(w.message) for w in caught}))

rows = ["| goal model | features | negatives: reversed | negatives: near-miss |", "|---|---|---|---|"]
for name in models:
    for feat in ("1d", "2d"):
        rows.append(f"| {name} | {feat} | {f1[name, feat, 'reversed']:.3f} | {f1[name, feat, 'near-miss']:.3f} |")
display(Markdown("**Test macro-F1 (held-out successes vs near-misses)**\n\n" + "\n".join(rows)))

# %% [markdown]
# How to read it: each cell is one monitor, fitted on the 12 training successes and 12 training negatives,
# scored on 30 + 30 held-out sequences. Near-miss negatives show the classifier the failure mode it must
# catch; reversed negatives are what one can use when no failures were recorded. The C-FlowHMM rows
# suffer from the over-confident training features described above: the boundary sits close to the
# training successes' f₁, so held-out successes fall on the wrong side (compare the Gaussian HMM's rows).
# (These numbers come from one split and one seed; the thesis-style runs in
# `cflow_jax.experiments.monitoring` average repeats and K.)
#
# The decision boundaries on the C-FlowHMM's features (a monitor says *success* above/right of its line):

# %%
name = "C-FlowHMM"
feats = features[name]
grid = plots.feature_grid(feats.values())  # (gx, gy, points): the plane the boundaries are drawn on

def boundaries(ax, which):
    for (feat, neg), (color, ls) in which.items():
        plots.decision_boundary(ax, monitors[name, feat, neg], grid, color, ls,
                                label=f"{feat}, {neg} negatives (F1 {f1[name, feat, neg]:.2f})")

lines = {("2d", "near-miss"): ("C2", "-"), ("1d", "near-miss"): ("C1", "--"), ("2d", "reversed"): ("C4", ":")}
fig, ax = plt.subplots(figsize=(7, 4.6))
plots.feature_scatter(ax, feats, f"{name}: monitoring features and decision boundaries")
boundaries(ax, lines)
ax.legend(fontsize=7, loc="center left", ncol=2)
boundary_fig = fig
plt.show()

# %% [markdown]
# ## Cross-fitted monitor
#
# The classifier above was fitted on the features of the very sequences the goal model was trained on,
# which a flexible model scores over-confidently (high f₁), while new successes score lower. With
# `cross_fit=True` the training demonstrations are split into folds **by demonstration id**; each
# fold's successes and near-misses are scored by a model refitted on the other folds' successes, and
# the classifier is fitted on those out-of-fold features. Because the fold models were fitted on fewer
# demonstrations than the full model, the monitor keeps them and by default scores a new execution with
# each fold model and decides on their mean features (`predict_with="folds"`; `"full"` scores with the original
# model). `groups=(pos_ids, neg_ids)` gives the demonstration id of every sequence so that a fold never
# splits a demonstration (here 2 training demos → 2 folds → 2 refits). The plot shows the classifier's
# boundary in the feature plane of the training features (`feature_set="thesis"`: the two features the
# plane has; a cross-fitted monitor otherwise scores the goal by coordinate, below).

# %%
model = models["C-FlowHMM"]
t0 = time.perf_counter()
mon_cf = cj.fit_monitor(model, train.success, train.near_miss, features="2d", feature_set="thesis",
                        cross_fit=True, groups=(train.success_ids, train.near_miss_ids), key=key)
f1_cf = cj.metrics.macro_f1(y_true, np.asarray(mon_cf.predict(model, test_batch)))
print(f"{mon_cf.info.num_refits} refits in {time.perf_counter() - t0:.1f} s")
print(f"test macro-F1: in-sample 2d monitor {f1['C-FlowHMM', '2d', 'near-miss']:.3f}, cross-fitted {f1_cf:.3f}")

fig, axes = plt.subplots(1, 2, figsize=(11, 4.0), sharex=True, sharey=True)
for ax, (title, mon) in zip(axes, [("in-sample training features", monitors[name, "2d", "near-miss"]),
                                   ("out-of-fold training features (cross_fit=True)", mon_cf)]):
    plots.training_features(ax, mon, feats["success", "test"], grid, title)
axes[0].legend(fontsize=7)
plt.show()

# %% [markdown]
# Out of fold, the training successes look like the *test* successes (pale dots): the classifier is now
# fitted on features that resemble what it will see at run time, the boundary moves away from the
# training successes, and the C-FlowHMM monitor's held-out F1 recovers. Cross-fitting costs one refit
# per fold; it matters most for flexible models (flows, many states), whose in-sample scores are the
# most optimistic.
#
# ## Choosing the features
#
# Beyond the thesis' two features, `feature_set="goal"` adds the **goal log-likelihood**: how likely
# the execution's last keyframe is under a Gaussian of where the training successes ended;
# `"goal_dims"` gives the same by coordinate (one column per dimension, so the classifier learns
# which coordinates define the goal: here the end position, not the end velocity);
# `"predictive"` adds three that localise a deviation along the way, `"all"` every column.
# `"contrast"` adds to the goal by coordinate a **near-miss model**: an HMM of the same kind fitted
# on the training near-misses (cross-fitted too), and the per-keyframe log-likelihood ratio of the
# goal model against it (its mean, its minimum, and a running sum as in a sequential test, which
# gives the monitor an alarm level). `"path"` scores the goal under the model's **own** emission (a
# C-FlowHMM's flow: a goal that is an arc, not a point), `"dtw"` the time-warped distances to the
# training successes and failures. The default, `feature_set="auto"`, cross-fits once on every
# column, scores each candidate set on the out-of-fold features of a demonstration it was not
# fitted on (no extra refits), and keeps `"contrast"` unless another set is better there by more
# than 0.05 nested macro-F1: with two demonstrations the nested scores are noisy, and a margin
# keeps the choice from chasing that noise ([the evidence](../docs/evidence/verdicts.md)).

# %%
groups = (train.success_ids, train.near_miss_ids)
mon_default = cj.fit_monitor(model, train.success, train.near_miss, groups=groups, key=key)  # "auto"
f1_default = cj.metrics.macro_f1(y_true, np.asarray(mon_default.predict(test_batch)))
mon_goal = cj.fit_monitor(model, train.success, train.near_miss, groups=groups, key=key, feature_set="goal_dims")
f1_goal = cj.metrics.macro_f1(y_true, np.asarray(mon_goal.predict(test_batch)))
for candidate, (nested_f1, nested_auc) in mon_default.feature_choice.scores.items():
    print(f"{candidate:>10}: nested macro-F1 {nested_f1:.3f}, AUC {nested_auc:.3f}")
print(f"test macro-F1: default (chose {mon_default.feature_set!r}) {f1_default:.3f}; 'goal_dims' {f1_goal:.3f}; "
      f"thesis features {f1_cf:.3f} (all cross-fitted)")

# %% [markdown]
# ## Online monitoring
#
# `cj.monitor_online(model, monitor, demos)` runs one forward pass and applies the monitor to **every
# prefix** x₁..x_t, as if the execution ended at t: `decision` (≥ 0 = success), `first_alarm` (the first
# keyframe judged a failure, −1 if none) and `final_success` (the verdict on the whole execution, equal
# to `monitor.predict`). Because the terminal probability is low until the model reaches an end state,
# *every* prefix is judged a failure early on; what matters is whether that clears by the end. Two
# columns are meant to be acted on while the robot moves: `probability`, the calibrated p(success) of
# each prefix, and `alarm`, raised at the keyframe where a running feature (here the likelihood
# ratio's running sum) falls below anything the out-of-fold training successes reached
# (`deviation_alarm`: the first such keyframe, −1 if none).

# %%
mon = mon_default  # the default monitor of the C-FlowHMM: cross-fitted, its evidence chosen
accepted = np.flatnonzero(np.asarray(mon.predict(test.success)))
print(f"the monitor accepts {len(accepted)} of {len(test.success)} held-out successes; we follow the first of them")
pair = test.success[[accepted[0]]].concatenate(test.near_miss[[0]])
online = cj.monitor_online(model, mon, pair)

fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
plots.lasa_trajectories(axes[0], cj.datasets.load_lasa_trajectories("Angle"), goal=False, label_axes=False)
plots.online_executions(axes[0], pair, online)
plots.online_decisions(axes[1], pair, online, title="online monitoring (default cross-fitted monitor, C-FlowHMM)")
online_fig = fig
plt.show()
print("first alarm (0-based keyframe):", np.asarray(online.first_alarm), "| settled alarm:", np.asarray(online.settled_alarm),
      "| final verdict:", np.asarray(online.final_success))
for label, r in (("success  ", 0), ("near-miss", 1)):
    n = int(pair.lengths[r])
    print(f"{label} p_success per keyframe", np.round(np.asarray(online.probability[r, :n], dtype=float), 2).tolist(),
          "| deviation alarm at", int(online.deviation_alarm[r]))

# %% [markdown]
# The successful execution (should the monitor reject a held-out success, the count above says so;
# we follow one it accepts) is judged a failure while it is on its way (its prefixes have not reached the end state),
# and the alarm clears when it arrives at the goal. The near-miss never reaches the end
# state, so its decision stays negative and the final verdict is *failure*. Online, an alarm that
# persists while the robot believes it has finished is the signal to act on. The calibrated
# probability says the same in numbers: low on the way, high once the success has arrived, low where
# the near-miss stops. `alarm` stays off on both: it watches the way an execution goes (it fires
# on near-misses that leave the path, e.g. detours), and this near-miss, the start of a successful
# motion, never leaves it: only its end gives it away, which the final verdict judges.
#
# The image in the README: the feature scatter with the decision boundaries (black: the cross-fitted
# monitor on the thesis' two features) and the online plot of the default monitor.

# %%
fig, axes = plt.subplots(1, 2, figsize=(12, 4.4))
plots.feature_scatter(axes[0], feats, "C-FlowHMM features, decision boundaries")
boundaries(axes[0], lines)
plots.decision_boundary(axes[0], mon_cf, grid, "k", linewidth=2.2, label=f"2d, near-miss, cross-fitted (F1 {f1_cf:.2f})")
axes[0].legend(fontsize=6, loc="center left", ncol=2)
plots.online_decisions(axes[1], pair, online, alarms=False, verdicts=("success", "failure"))
plots.save_readme_image(fig, "02_monitoring.png")
plt.show()
