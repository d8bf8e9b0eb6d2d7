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
# # 04 · Disjoint clusters: the unimodal base's limitation and a mixture-base fix
#
# The thesis (section 5.9, figures 5.10–5.13) points out a limitation of the C-FlowHMM: each hidden
# state's emission is a normalizing flow applied to a **unimodal** base distribution. A flow is a
# smooth invertible map, so it turns one connected blob into one connected blob. When a single state
# has to cover two **disjoint** clusters, the learned density keeps a bridge of mass between them and
# the model's samples land in the empty gap.
#
# In this notebook we
#
# 1. build the thesis' toy data: 4 clusters, 3 hidden states, the two middle clusters share a state,
# 2. fit a 3-state C-FlowHMM with the unimodal base (the limitation), a 4-state one (the thesis' first
#    remedy: one more state), and look at likelihood-guided sampling (the thesis' second remedy),
# 3. fit a 3-state C-FlowHMM whose state bases are **learned mixtures of Gaussians**
#    (`CFlowHMMConfig(base_components=2)`), a fix that goes beyond the thesis, and
# 4. compare the fraction of samples in the gap and the held-out log-likelihood of all of them.
#
# It runs on a laptop CPU in about a minute (three EM fits, most of it JAX compiling).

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
import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Markdown, display

import cflow_jax as cj
from cflow_jax import plots
from cflow_jax.data.toy import TOY_GAP_REGION, gap_fraction, toy_clusters
from cflow_jax.experiments.disjoint import marginal_log_density, run_disjoint, summary_rows
from cflow_jax.experiments.store import markdown_table

print("cflow_jax", cj.__version__, "| jax", jax.__version__, "| devices:", jax.devices())


# %% [markdown]
# ## 1. The toy data (thesis figure 5.10)
#
# Every sequence has 3 keyframes: one from the **left** cluster, one from the **middle** — either the
# top or the bottom cluster, chosen per sequence — and one from the **right** cluster. The hidden
# states are left, middle and right, so the middle state must cover two clusters 3 units apart with
# nothing in between. The dashed box is `TOY_GAP_REGION`, the empty gap; `gap_fraction` measures how
# many points fall inside it (about 0.1 % of true middle keyframes do).

# %%
demos, states, middle = toy_clusters(jax.random.PRNGKey(0), 100)
x = np.asarray(demos.x)
g = TOY_GAP_REGION

fig, ax = plt.subplots(figsize=(5, 3.4))
plots.toy_keyframes(ax, x, {0: "left", 1: "middle (top / bottom)", 2: "right"})
plots.gap_box(ax, g)
ax.set_xlim(-4.5, 4.5); ax.set_ylim(-3, 3); ax.legend(fontsize=7, loc="upper left")
ax.set_title("toy keyframes (100 sequences); dashed: the gap region")
plt.show()
print(f"gap fraction of the true keyframes: {gap_fraction(x):.2%} (middle ones: {gap_fraction(x[:, 1]):.2%})")

# %% [markdown]
# ## 2. Fit the models, sample them, score held-out sequences
#
# `run_disjoint` (in `cflow_jax/experiments/disjoint.py`) fits, on the same 100 training sequences and
# with the same flow (4 coupling layers, the default `CFlowHMMConfig`):
#
# * **standard K=3**: the unimodal base, 3 states;
# * **standard K=4**: the unimodal base, 4 states (started from k-means so that each cluster gets a state);
# * **mixture base K=3**: `base_components=2`, each state's base is a learned mixture of 2 diagonal
#   Gaussians in the flow's output space, trained jointly with the flow in every M-step and started
#   from a k-means split of each state's keyframes.
#
# It then draws 2000 sequences from each model, and, for **likelihood-guided sampling**, draws a pool
# of sequences from the standard K=3 model and keeps the 10 % with the highest log p(x). The held-out
# score is the forward log-likelihood of 300 fresh toy sequences per keyframe.

# %%
t0 = time.perf_counter()
res = run_disjoint(jax.random.PRNGKey(0), num_train=100, num_test=300, num_samples=2000,
                   guided_pool=10000, guided_keep=0.1, components=2)
print(f"fitted and sampled in {time.perf_counter() - t0:.1f} s")
for name, r in res["results"].items():
    print(f"{name:38s} EM iterations {r['em_iterations']:3d}")

# %% [markdown]
# ## 3. Densities and samples (thesis figures 5.11–5.13)
#
# Each panel shows the model's learned keyframe density, sum_k w_k p(x | s = k) with w_k the states'
# occupancy on the training data, as a heat map, and 600 of its sampled keyframes as white dots.
# Every model is fitted from 3 keys and the best fit by training log-likelihood is kept.

# %%
names = list(res["results"])
models, samples, train = res["models"], res["samples"], res["train"]
fig, axes = plt.subplots(2, 2, figsize=(10, 6.6))
for ax, name in zip(axes.ravel(), names):
    model = models.get(name, models["standard K=3"])  # guided sampling uses the K=3 model
    occupancy = np.asarray(cj.posteriors(model, train)).sum((0, 1))
    r = res["results"][name]
    plots.density_2d(marginal_log_density(model, occupancy), points=samples[name].reshape(-1, 2)[:600],
                     resolution=150, ax=ax,
                     title=f"{name}\ngap {r['gap_fraction_middle']:.1%} of middle-state samples, "
                           f"held-out {r['held_out_ll_per_keyframe']:.3f}")
    plots.gap_box(ax, g)
    ax.set_xlim(-4.5, 4.5); ax.set_ylim(-3, 3)
    ax.title.set_fontsize(9)
fig.tight_layout()
plots.save_readme_image(fig, "04_disjoint_clusters.png")
plt.show()

# %% [markdown]
# What the four panels show:
#
# * **standard K=3** (top left): the middle state's density is one connected shape stretched over the
#   top and bottom clusters, with a ridge of mass between them where no demonstration ever went
#   (thesis figure 5.11). Depending on the fit the ridge runs straight through the dashed box or
#   curves around it (as the best of the 3 fits here does), so the table also counts *off-cluster*
#   samples: those more than 3 std from every true cluster centre.
# * **standard K=4** (top right): with a fourth state, top and bottom each get their own state and the
#   gap empties (figure 5.12). The price is that the state structure no longer matches the task: the
#   "middle" step is now two states, and K had to be chosen knowing the data.
# * **likelihood-guided** (bottom left): the K=3 model's density is unchanged; keeping the most likely
#   10 % of its samples removes most gap samples, but the kept samples collapse onto the centres of
#   the modes (their mean distance to the nearest cluster centre, below, is far below that of real
#   data): the samples no longer show the demonstrations' spread (figure 5.13).
# * **mixture base K=3** (bottom right): the middle state's base has two components, one per cluster,
#   so the one middle state covers both clusters with no bridge between them, and samples keep the
#   data's spread.

# %% [markdown]
# ## 4. Gap fractions and held-out log-likelihoods
#
# *gap fraction*: share of sampled keyframes inside the gap box (all keyframes, and those emitted by the
# middle state(s) only); *off-cluster fraction*: share more than 3 std from every cluster centre
# (real data: 1.1 %); *held-out log-lik / keyframe*: fresh toy sequences (higher is better; the
# guided row repeats the K=3 model's, since guided sampling changes only how samples are drawn);
# *mean dist. to centre*: mean distance of a sampled keyframe to its nearest true cluster centre
# (real data: 0.376).

# %%
display(Markdown(markdown_table(*summary_rows(res))))
mix_name = names[-1]
mix, std3 = res["results"][mix_name], res["results"]["standard K=3"]
print(f"mixture base: gap {mix['gap_fraction_middle']:.2%} of middle-state samples "
      f"(target < 2%), held-out {mix['held_out_ll_per_keyframe']:.3f} vs standard K=3 "
      f"{std3['held_out_ll_per_keyframe']:.3f}")

# %% [markdown]
# **Reading the table.** The unimodal 3-state model puts samples on the bridge between the middle
# clusters (in the gap box, or beside it: see its off-cluster fraction). Adding a state or filtering samples by likelihood removes them, but either changes the
# model's structure or distorts the samples. The mixture base keeps 3 states, leaves the gap
# essentially empty and has a *higher* held-out log-likelihood than the unimodal 3-state model,
# because its density no longer wastes mass on the gap. The 4-state model scores about as high
# (within a hundredth of a nat per keyframe in this run): its extra state is
# an exact description of this toy data.
#
# **Using it.** `cj.CFlowHMMConfig(num_states=K, base_components=M)` (M = 1, the default, is the
# unimodal base, unchanged); in the experiment runners the model kind is `"cflow-mix"`. The numbers
# for other seeds come from `python -m cflow_jax.experiments.disjoint --seed S --out results/disjoint.json`.
