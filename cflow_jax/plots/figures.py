"""Matplotlib figures: monitoring F1 against K (thesis figures 5.5-5.8) or the number of
training demos, F1 of every near-miss family by model and monitor, log-likelihood traces (figure 5.9), densities and samples in 2-D (figures
5.11-5.13)."""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np


def _pyplot():
    import matplotlib

    if matplotlib.get_backend().lower() not in ("agg",) and not _in_notebook():
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _in_notebook() -> bool:
    try:
        from IPython import get_ipython

        return get_ipython() is not None and "IPKernelApp" in get_ipython().config
    except Exception:
        return False


def _f1_lines(ax, curves, xlabel: str, title: str) -> None:
    """One line per name with its band: curves[name] = (x, mean F1, half-width)."""
    for name, (xs, mean, half) in curves.items():
        xs, mean, half = (np.asarray(v, float) for v in (xs, mean, half))
        ax.plot(xs, mean, marker="o", label=name)
        ax.fill_between(xs, mean - half, mean + half, alpha=0.15)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("macro-F1 (test)")
    ax.set_ylim(0.0, 1.02)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)


def f1_against_k(curves: Mapping[str, tuple[Sequence[int], Sequence[float], Sequence[float]]], title: str = "", ax=None):
    """One line per model: curves[name] = (Ks, mean F1, std F1). Returns the figure."""
    plt = _pyplot()
    fig, ax = (ax.figure, ax) if ax is not None else plt.subplots(figsize=(5.5, 3.8))
    _f1_lines(ax, curves, "number of hidden states K", title)
    fig.tight_layout()
    return fig


def f1_against_training_demos(panels: Mapping[str, Mapping[str, tuple[Sequence[int], Sequence[float], Sequence[float]]]], title: str = ""):
    """One panel per near-miss family, one line per model: panels[family][model] = (numbers of
    training demos, mean F1, half-width of its interval). Returns the figure."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(panels), figsize=(3.4 * len(panels), 3.4), squeeze=False)
    for ax, (family, curves) in zip(axes[0], panels.items()):
        _f1_lines(ax, curves, "training demonstrations", family)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def f1_by_family(panels: Mapping[str, Mapping[str, tuple[Sequence[float], Sequence[float]]]], families: Sequence[str], title: str = ""):
    """Grouped bars, one panel per monitor and one bar per model at every near-miss family:
    panels[monitor][model] = (mean F1 per family, half-width of its interval per family; NaN:
    no bar). A model keeps its colour across panels. Returns the figure."""
    plt = _pyplot()
    names = list(dict.fromkeys(m for bars in panels.values() for m in bars))
    colours = {m: f"C{i % 10}" for i, m in enumerate(names)}
    fig, axes = plt.subplots(1, len(panels), figsize=(max(4.0, 1.3 * len(families)) * len(panels), 3.9), squeeze=False, sharey=True)
    x = np.arange(len(families))
    for ax, (panel, bars) in zip(axes[0], panels.items()):
        width = 0.8 / max(1, len(bars))
        for i, (name, (mean, half)) in enumerate(bars.items()):
            mean, half = np.asarray(mean, float), np.nan_to_num(np.asarray(half, float))
            ax.bar(x + (i - (len(bars) - 1) / 2) * width, mean, width, yerr=half, color=colours[name], label=name, capsize=1.5,
                   error_kw={"lw": 0.7})
        ax.set_xticks(x, families, fontsize=8)
        ax.set_ylim(0.0, 1.05)
        ax.set_title(panel, fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].set_ylabel("macro-F1 (test)")
    handles = {label: h for ax in axes[0] for h, label in zip(*ax.get_legend_handles_labels())}
    fig.legend([handles[m] for m in names], names, loc="lower center", ncol=min(len(names), 7), fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    return fig


def log_likelihood_traces(traces: Mapping[str, Sequence[float]], stop_iteration: int | None = None, title: str = "", ax=None):
    """Log-likelihood per keyframe against EM iteration, one line per fit or data set (figure 5.9).

    traces: name -> values (divide ``model.info.trace``, a per-demo mean, by the mean length,
    and drop its NaN tail past ``model.info.iterations``)."""
    plt = _pyplot()
    fig, ax = (ax.figure, ax) if ax is not None else plt.subplots(figsize=(5.5, 3.8))
    for name, values in traces.items():
        values = np.asarray(values, float)
        ax.plot(np.arange(1, len(values) + 1), values, label=name)
    if stop_iteration is not None:
        ax.axvline(stop_iteration, color="k", ls="--", lw=1, label="convergence criterion met")
    ax.set_xlabel("EM iteration")
    ax.set_ylabel("log-likelihood per keyframe")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def density_2d(log_density_fn, extent=(-4.5, 4.5, -3.0, 3.0), resolution=200, points=None, title: str = "", ax=None):
    """Heat map of exp(log_density_fn(grid (N, 2))) with optional scattered points (N, 2)."""
    plt = _pyplot()
    fig, ax = (ax.figure, ax) if ax is not None else plt.subplots(figsize=(5, 3.6))
    xs = np.linspace(extent[0], extent[1], resolution)
    ys = np.linspace(extent[2], extent[3], resolution)
    gx, gy = np.meshgrid(xs, ys)
    grid = np.stack([gx.ravel(), gy.ravel()], 1)
    dens = np.exp(np.asarray(log_density_fn(grid), float)).reshape(gy.shape)
    ax.imshow(dens, extent=extent, origin="lower", aspect="auto", cmap="viridis")
    if points is not None:
        points = np.asarray(points)
        ax.scatter(points[:, 0], points[:, 1], s=4, c="w", alpha=0.6)
    ax.set_title(title)
    fig.tight_layout()
    return fig


def save(fig, path) -> None:
    """Write ``fig`` to ``path`` (the format from its suffix, 120 dpi) and close it."""
    fig.savefig(path, dpi=120)
    _pyplot().close(fig)
