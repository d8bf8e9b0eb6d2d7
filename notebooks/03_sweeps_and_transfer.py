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
# # 03 · Hidden-state sweeps and transfer to a new skill
#
# Two practical questions about goal models:
#
# 1. **How many hidden states?** `cj.sweep` fits one model per (K, seed) pair as **one compiled, vmapped
#    program** (states beyond each member's K are masked) and scores them on training and held-out demos.
# 2. **A new, similar skill with one demonstration?** Reuse a model of a known skill: `cj.fine_tune`
#    (EM on the target demos starting from the source model — any model kind, here a C-FlowHMM) and
#    `cj.state_traversal_transfer` (the thesis' Algorithm 1 for Gaussian HMMs: move the source states
#    toward the target keyframes, add states where nothing fits). We compare them by monitoring macro-F1
#    with a model trained on the target demo alone.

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
import os, time

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Markdown, display

import cflow_jax as cj
from cflow_jax import plots
from cflow_jax.monitor import fit_monitor_from_features

print("cflow_jax", cj.__version__, "| jax", jax.__version__, "| devices:", jax.devices())


# %% [markdown]
# ## 1. A sweep over the number of hidden states
#
# Source skill: LASA **JShape**, 2 of 7 demonstrations for training. We sweep K = 3..6 with 2 seeds for
# the Gaussian HMM (8 members in one program) and pass the held-out successes as `held_out`. Member
# (K, seed) is exactly `cj.fit(cfg.replace(num_states=K), demos, key=jax.random.PRNGKey(seed))`.
#
# The default initialisation (`init="segments"`: every sequence split left to right into K segments)
# does not depend on the key, so for the Gaussian HMM all seeds would give the same model; with
# `init="kmeans"` (k-means++ seeding) the seed picks the starting point.

# %%
key = jax.random.PRNGKey(0)
source = cj.datasets.lasa_keyframes("JShape", key)
src_train, src_test = cj.datasets.train_test_split(source, jax.random.PRNGKey(1))

t0 = time.perf_counter()
res = cj.sweep(cj.GaussianHMMConfig(num_states=3, init="kmeans"), src_train.success,
               num_states=range(3, 7), seeds=range(2), held_out=src_test.success)
print(res, f"in {time.perf_counter() - t0:.1f} s")
print("EM iterations per member (K x seed):\n", np.asarray(res.iterations))

# %%
ks = np.asarray(res.num_states)
per_kf_train = np.asarray(res.train_log_likelihood) / float(np.mean(np.asarray(src_train.success.lengths)))
per_kf_held = np.asarray(res.held_out_log_likelihood) / float(np.mean(np.asarray(src_test.success.lengths)))

def plot_sweep(ax):
    plots.sweep_scores(ax, ks, res.seeds, per_kf_train, per_kf_held, "Gaussian HMM sweep on 'JShape'")

fig, ax = plt.subplots(figsize=(6, 3.8))
plot_sweep(ax)
plt.show()

# %% [markdown]
# Dots and squares are the two seeds, lines their mean. Both curves climb from K = 3 to K = 4 and then
# change little: past four states the choice of K hardly matters, which is the robustness to K the
# thesis measures over K = 3..9. The gap between the curves is what fitting 12 sequences from only two
# demonstrations costs on new ones. `res.best("held_out")` picks the member with the highest held-out
# log-likelihood, and any member comes out as an ordinary model with exactly K states:

# %%
k_best, seed_best = res.best("held_out")
member = res.model(num_states=k_best, seed=seed_best)
print(f"best held-out member: K={k_best}, seed={seed_best}; model has {member.num_states} states")
ll = np.asarray(cj.log_likelihood(member, src_test.success))
print(f"its mean held-out log-likelihood: {ll.mean():.3f} "
      f"(sweep said {float(res.held_out_log_likelihood[res.num_states.index(k_best), res.seeds.index(seed_best)]):.3f})")

# %% [markdown]
# ## 2. Fine-tune transfer of a C-FlowHMM: JShape → JShape_2
#
# The target skill, **JShape_2**, is a similar J-shaped motion. Its split keeps **1 of 7** demonstrations
# for training (`train_fraction=0.15`, the thesis' transfer protocol) — 6 keyframe sequences. We compare
#
# * **fine-tuned**: a C-FlowHMM fitted on the source's training demos, then `cj.fine_tune`d on the
#   target demo (EM continues from the source parameters and keeps the source's standardisation) —
#   once briefly (`max_iters=3`) and once to convergence;
# * **target only**: a C-FlowHMM fitted on the target demo alone;
# * **source only**: the source model used as is.
#
# Each is scored by a 2-D monitor with near-miss negatives of the target's training demo, on the
# target's 6 held-out demonstrations (successes vs near-misses). To score each model once, we compute
# the features of all target sequences in one batch and fit the classifier with
# `cflow_jax.monitor.fit_monitor_from_features` — what `cj.fit_monitor` does after scoring.

# %%
target = cj.datasets.lasa_keyframes("JShape_2", key)
tgt_train, tgt_test = cj.datasets.train_test_split(target, jax.random.PRNGKey(2), train_fraction=0.15)
print("target training demos:", np.unique(tgt_train.success_ids), f"({len(tgt_train.success)} sequences)")

# Every target sequence in one batch: each model is scored by one compiled call.
parts = [tgt_train.success, tgt_train.near_miss, tgt_test.success, tgt_test.near_miss]
tgt_all = parts[0].concatenate(parts[1]).concatenate(parts[2]).concatenate(parts[3])
edges = np.cumsum([0] + [len(p) for p in parts])
y_true = np.r_[np.ones(len(tgt_test.success), bool), np.zeros(len(tgt_test.near_miss), bool)]

def monitor_f1(model):
    """Test macro-F1 of a 2-D monitor fitted on the target's training successes vs near-misses.

    The same as cj.fit_monitor(model, tgt_train.success, tgt_train.near_miss) followed by
    mon.predict(model, test demos), with the features computed once for all sequences.
    """
    f = np.asarray(cj.monitor_features(model, tgt_all))
    mon = fit_monitor_from_features(f[edges[0]:edges[1]], f[edges[1]:edges[2]], features="2d")
    return cj.metrics.macro_f1(y_true, np.asarray(mon.decide(f[edges[2]:])) >= 0)

K = 5
# One fixed capacity for every fit: with a single target demonstration nothing can be held out to
# choose one (the default, capacity="auto", then fits this same level and says so).
cfg = cj.CFlowHMMConfig(num_states=K, capacity="fixed")
t0 = time.perf_counter()
src_flow = cj.fit(cfg, src_train.success, key=key)
brief = cj.fine_tune(src_flow, tgt_train.success, key=key, max_iters=3)
tuned = cj.fine_tune(src_flow, tgt_train.success, key=key)
alone = cj.fit(cfg, tgt_train.success, key=key)
print(f"four C-FlowHMM fits in {time.perf_counter() - t0:.1f} s; "
      f"the full fine-tune ran {int(tuned.info.iterations)} EM iterations")

transfer_models = {
    "C-FlowHMM source only": src_flow,
    "C-FlowHMM fine-tuned, 3 EM iterations": brief,
    "C-FlowHMM fine-tuned to convergence": tuned,
    "C-FlowHMM target only": alone,
}
transfer_f1 = {name: monitor_f1(model) for name, model in transfer_models.items()}
for name, value in transfer_f1.items():
    print(f"{name:40s} test macro-F1 {value:.3f}")

# %% [markdown]
# ## 3. State Traversal Transfer of a Gaussian HMM
#
# `cj.state_traversal_transfer(source_hmm, target_demos, alpha=0.3)` walks through the target keyframes:
# a keyframe that some source state explains well enough (log-density ≥ `log_prob_threshold`; by default
# the source's broadest state at its 99.999 % contour) pulls that state toward it by a step `alpha`; a
# keyframe that no state explains opens a **new state**. Then the emissions are frozen and the initial,
# transition and end probabilities are learned on the target demos by Baum-Welch.

# %%
src_hmm = cj.fit(cj.GaussianHMMConfig(num_states=K), src_train.success, key=key)
traversed = cj.state_traversal_transfer(src_hmm, tgt_train.success, alpha=0.3, key=key)
hmm_alone = cj.fit(cj.GaussianHMMConfig(num_states=K), tgt_train.success, key=key)
print(f"states: source {src_hmm.num_states} -> after traversal {traversed.num_states}")

gaussians = {
    "Gaussian HMM source only": src_hmm,
    "Gaussian HMM, state traversal": traversed,
    "Gaussian HMM target only": hmm_alone,
}
transfer_models.update(gaussians)
transfer_f1.update({name: monitor_f1(model) for name, model in gaussians.items()})
rows = ["| model (JShape → JShape_2, 1 target demo) | states | test macro-F1 |", "|---|---|---|"]
for name, value in transfer_f1.items():
    rows.append(f"| {name} | {transfer_models[name].num_states} | {value:.3f} |")
display(Markdown("\n".join(rows)))


# %% [markdown]
# **Reading the table** (one split, one seed: an example, not a ranking — the thesis-style runs in
# `cflow_jax/experiments/transfer.py` average repeats and K). In this run the models that were *not*
# fitted to the single target demonstration — the source models used as they are — give the best
# monitors; every model that EM fitted to that one demonstration, even for three iterations, gives a
# monitor that calls every held-out execution the same (macro-F1 0.333). It is the effect notebook 02
# found: the monitor is fitted on the features of the very sequences the model was trained on, and
# with one demonstration those are extremely over-confident, so held-out successes are rejected.
# Cross-fitting would need at least two target demonstrations. With one, the source model as it is
# is the safer monitor here, as in the transfer experiment on truncations, where the source used
# unchanged was the best monitor over 2 pairs x 5 repeats ([the evidence](../docs/evidence/transfer.md)).
#
# State Traversal kept the source's states (moving those that explain target keyframes) and opened a
# new state where no source state fitted; its transition and end probabilities were then learned on
# the target demonstration alone, which brings the same over-confidence.
#
# Where the traversed model's extra states went: the source states (moved) and the new ones, over the
# target demonstration.

# %%
def state_means(model):
    """(K, D) state means in data units (Gaussian emissions live on standardised data)."""
    return np.asarray(model.emission.means) * np.asarray(model.scale) + np.asarray(model.shift)

fig, axes = plt.subplots(1, 2, figsize=(11, 4))
plots.transfer_state_means(axes[0], cj.datasets.load_lasa_trajectories("JShape"), cj.datasets.load_lasa_trajectories("JShape_2"),
                           tgt_train.success, state_means(src_hmm), state_means(traversed), K,
                           names=("JShape (source)", "JShape_2 (target)"))

def plot_f1(ax):
    plots.f1_bars(ax, transfer_f1, "test macro-F1 on JShape_2 (1 training demo)", "transfer vs target-only")

plot_f1(axes[1])
plt.tight_layout()
plt.show()

# %% [markdown]
# The image in `notebooks/images/`: the sweep (robustness to K) and the transfer comparison.

# %%
fig, axes = plt.subplots(1, 2, figsize=(12, 4))
plot_sweep(axes[0])
plot_f1(axes[1])
plt.tight_layout()
plots.save_readme_image(fig, "03_sweeps_and_transfer.png")
plt.show()
