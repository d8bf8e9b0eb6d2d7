"""The panels the tutorial notebooks draw. Every function draws on a given matplotlib ``ax``
(and returns what a colour bar or legend needs); array shapes are in the docstrings."""

from __future__ import annotations

import os
from typing import Mapping

import numpy as np

GROUP_COLORS = {"success": "C0", "near-miss": "C3", "reversed": "C7"}


def save_readme_image(fig, name: str, directory: str = "images") -> None:
    """Writes fig to <directory>/<name> when CFLOW_JAX_WRITE_IMAGES=1 (how the README images are made;
    the test suite leaves the repository untouched)."""
    if os.environ.get("CFLOW_JAX_WRITE_IMAGES") == "1":
        os.makedirs(directory, exist_ok=True)
        fig.savefig(os.path.join(directory, name), dpi=110, bbox_inches="tight", metadata={"Software": None})
        print("wrote", os.path.join(directory, name))


# ----------------------------------------------------------------------------- 01 quickstart


def lasa_trajectories(ax, trajectories, color="0.85", goal: bool = True, label_axes: bool = True, lw: float = 1, **style) -> None:
    """The full LASA trajectories (R, T, >= 2) as thin lines; goal: the origin as a star."""
    for tr in np.asarray(trajectories):
        ax.plot(tr[:, 0], tr[:, 1], color=color, lw=lw, zorder=0, **style)
    if goal:
        ax.plot(0, 0, "k*", ms=10, zorder=3)  # every LASA motion ends at the origin
    if label_axes:
        ax.set_xlabel("x [mm]"); ax.set_ylabel("y [mm]")


def keyframe_sequences(ax, demos, fmt: str = "o-", **style) -> None:
    """Every sequence of a Demos batch, positions (first two features) joined in time order."""
    for seq in demos.to_sequences():
        ax.plot(seq[:, 0], seq[:, 1], fmt, **style)


def posterior_path(ax, posterior, path, title: str):
    """p(s_t = k | x) of one sequence, posterior (T, K), as an image, its Viterbi path (T,) on top."""
    posterior, path = np.asarray(posterior), np.asarray(path)
    n = len(path)
    im = ax.imshow(posterior.T, origin="lower", aspect="auto", cmap="Blues", vmin=0, vmax=1)
    ax.plot(np.arange(n), path, "o-", color="C1", label="Viterbi path")
    ax.set_xlabel("keyframe t"); ax.set_ylabel("hidden state k")
    ax.set_title(title)
    ax.legend(loc="upper left", fontsize=8)
    return im


def state_samples(ax, x, states, num_states: int | None = None, **style):
    """Sampled keyframes x (N, >= 2) coloured by their hidden state (N,). Returns the scatter."""
    x, states = np.asarray(x), np.asarray(states)
    limits = {} if num_states is None else {"vmin": 0, "vmax": num_states - 1}
    return ax.scatter(x[:, 0], x[:, 1], c=states, cmap="viridis", s=8, alpha=0.7, **limits, **style)


# ----------------------------------------------------------------------------- 02 monitoring


def feature_grid(features, size: int = 300, margin: float = 0.08):
    """A (size, size) grid over the range of 2-D feature arrays (each (R, 2)) plus a margin.
    Returns (gx, gy, points (size * size, 2) float32)."""
    allf = np.concatenate([np.asarray(f) for f in features])
    lo, hi = allf.min(0), allf.max(0)
    pad = margin * (hi - lo)
    gx, gy = np.meshgrid(np.linspace(lo[0] - pad[0], hi[0] + pad[0], size), np.linspace(lo[1] - pad[1], hi[1] + pad[1], size))
    return gx, gy, np.stack([gx.ravel(), gy.ravel()], -1).astype(np.float32)


def feature_scatter(ax, features: Mapping, title: str, colors: Mapping = GROUP_COLORS) -> None:
    """Monitoring features {(group, "train" | "test"): (R, 2)}: training ones large and outlined."""
    for (group, split), f in features.items():
        f = np.asarray(f)
        train = split == "train"
        ax.scatter(f[:, 0], f[:, 1], s=22 if train else 12, color=colors[group], marker="s" if train else "o",
                   alpha=0.9 if train else 0.45, edgecolor="k" if train else "none", lw=0.5, label=f"{split} {group}")
    ax.set_xlabel("f₁ = log-likelihood per keyframe")
    ax.set_ylabel("f₂ = log terminal probability")
    ax.set_title(title)


def decision_boundary(ax, monitor, grid, color: str, linestyle: str = "-", linewidth: float = 1.8, label: str | None = None) -> None:
    """The zero level of monitor.decide over grid = feature_grid(...) = (gx, gy, points)."""
    gx, gy, points = grid
    dec = np.asarray(monitor.decide(points)).reshape(gx.shape)
    ax.contour(gx, gy, dec, levels=[0.0], colors=[color], linestyles=[linestyle], linewidths=linewidth)
    if label is not None:
        ax.plot([], [], color=color, ls=linestyle, lw=linewidth, label=label)


def training_features(ax, monitor, test_success, grid, title: str) -> None:
    """A monitor's training features (monitor.info) by label, test successes (R, 2) faint, its boundary."""
    f, lab = np.asarray(monitor.info.features), np.asarray(monitor.info.labels)
    ax.scatter(f[lab, 0], f[lab, 1], color="C0", s=18, label="train success")
    ax.scatter(f[~lab, 0], f[~lab, 1], color="C3", s=18, label="train near-miss")
    ts = np.asarray(test_success)
    ax.scatter(ts[:, 0], ts[:, 1], color="C0", s=8, alpha=0.3, label="test success")
    decision_boundary(ax, monitor, grid, "C2")
    ax.set_title(title, fontsize=10); ax.set_xlabel("f₁"); ax.set_ylabel("f₂")


def online_executions(ax, pair, online, labels=(("success", "C0"), ("near-miss", "C3"))) -> None:
    """The executions of ``pair`` (Demos) in the plane; filled keyframes: prefix judged success (``online``)."""
    for r, (_, color) in enumerate(labels):
        n = int(pair.lengths[r])
        seq = np.asarray(pair.x[r, :n])
        ok = np.asarray(online.success[r, :n])
        ax.plot(seq[:, 0], seq[:, 1], "-", color=color, lw=1)
        ax.scatter(seq[ok, 0], seq[ok, 1], color=color, s=40, marker="o", zorder=3)
        ax.scatter(seq[~ok, 0], seq[~ok, 1], facecolor="white", edgecolor=color, s=40, marker="o", zorder=3)
    ax.set_title("the two executions (filled = prefix judged success)")
    ax.plot(0, 0, "k*", ms=10)


def online_decisions(ax, pair, online, title: str = "online monitoring", alarms: bool = True, verdicts=("success", "FAILURE"),
                     labels=(("success", "C0"), ("near-miss", "C3"))) -> None:
    """The decision of every prefix (``cj.monitor_online``) against keyframes seen; x: first alarms."""
    for r, (label, color) in enumerate(labels):
        n = int(pair.lengths[r])
        dec = np.asarray(online.decision[r, :n])
        verdict = verdicts[0] if bool(online.final_success[r]) else verdicts[1]
        ax.plot(np.arange(1, n + 1), dec, "o-", color=color, label=f"{label} execution → {verdict}")
        first = int(online.first_alarm[r])
        if alarms and first >= 0:
            ax.plot(first + 1, dec[first], "x", color="k", ms=12, mew=2)
    if alarms:
        ax.plot([], [], "kx", ms=10, mew=2, label="first alarm")
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xlabel("keyframes seen t"); ax.set_ylabel("decision of the prefix (≥ 0: success)")
    ax.set_title(title)
    ax.legend(fontsize=8)


# ----------------------------------------------------------------------------- 03 sweeps and transfer


def sweep_scores(ax, num_states, seeds, train, held_out, title: str) -> None:
    """Per-keyframe train and held-out log-likelihoods (len(num_states), len(seeds)) of a sweep."""
    ks = np.asarray(num_states)
    for values, label, color in ((np.asarray(train), "train", "C0"), (np.asarray(held_out), "held-out", "C1")):
        for j, _ in enumerate(seeds):
            ax.plot(ks, values[:, j], "o" if j == 0 else "s", color=color, alpha=0.5, ms=5)
        ax.plot(ks, values.mean(1), "-", color=color, label=f"{label} (mean over seeds)")
    ax.set_xlabel("number of hidden states K"); ax.set_ylabel("log-likelihood per keyframe")
    ax.set_xticks(ks); ax.grid(alpha=0.3); ax.legend(fontsize=8)
    ax.set_title(title)


def transfer_state_means(ax, source_trajectories, target_trajectories, target_demos, source_means, new_means, num_source_states: int,
                         names=("source", "target")) -> None:
    """State Traversal Transfer: source state means (K, >= 2), the moved ones and the new ones
    (new_means (K', >= 2), the first K the moved source states), over the two skills' trajectories."""
    lasa_trajectories(ax, source_trajectories, color="C0", goal=False, label_axes=False, alpha=0.25)
    lasa_trajectories(ax, target_trajectories, color="C1", goal=False, label_axes=False, alpha=0.25)
    ax.plot([], [], color="C0", label=names[0]); ax.plot([], [], color="C1", label=names[1])
    keyframe_sequences(ax, target_demos, ".", color="C1", ms=5)
    k = num_source_states
    m_src, m_new = np.asarray(source_means), np.asarray(new_means)
    ax.scatter(m_src[:, 0], m_src[:, 1], marker="s", s=60, facecolor="none", edgecolor="C0", lw=2, label="source states")
    ax.scatter(m_new[:k, 0], m_new[:k, 1], marker="s", s=40, color="C2", label="moved source states")
    if len(m_new) > k:
        ax.scatter(m_new[k:, 0], m_new[k:, 1], marker="*", s=120, color="C3", label="new states")
    ax.set_title("State Traversal Transfer: state means (position)")
    ax.legend(fontsize=7); ax.set_xlabel("x [mm]"); ax.set_ylabel("y [mm]")


def f1_bars(ax, f1: Mapping[str, float], xlabel: str, title: str) -> None:
    """Horizontal bars of macro-F1 per method ({name: F1}); transfer methods green, target-only orange."""
    names = list(f1)
    cols = ["C2" if "fine" in n or "traversal" in n else ("C1" if "target" in n else "C7") for n in names]
    ax.barh(range(len(names)), [f1[n] for n in names], color=cols)
    ax.set_yticks(range(len(names))); ax.set_yticklabels(names, fontsize=8); ax.invert_yaxis()
    ax.set_xlim(0, 1.05); ax.set_xlabel(xlabel)
    for i, n in enumerate(names):
        ax.text(f1[n] + 0.01, i, f"{f1[n]:.2f}", va="center", fontsize=8)
    ax.set_title(title)


# ----------------------------------------------------------------------------- 04 disjoint clusters


def gap_box(ax, region) -> None:
    """The toy data's gap region (x_min, x_max, y_min, y_max fields) as a dashed red box."""
    from matplotlib.patches import Rectangle

    ax.add_patch(Rectangle((region.x_min, region.y_min), region.x_max - region.x_min, region.y_max - region.y_min,
                           fill=False, ls="--", color="tab:red", lw=1.2))


def toy_keyframes(ax, x, names: Mapping[int, str], colors=("tab:blue", "tab:orange", "tab:green")) -> None:
    """Toy keyframes x (R, T, 2), step k coloured as state k and labelled names[k]."""
    x = np.asarray(x)
    for k, c in zip(sorted(names), colors):
        ax.scatter(x[:, k, 0], x[:, k, 1], s=8, c=c, label=f"state {k}: {names[k]}")
