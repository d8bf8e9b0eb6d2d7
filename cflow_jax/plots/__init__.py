"""Matplotlib figures. ``figures``: the experiments' figures (monitoring F1 against K, thesis
figures 5.5-5.8, and against the number of training demos; F1 by family, model and monitor;
log-likelihood traces, figure 5.9; 2-D densities and samples, figures 5.11-5.13). ``tutorials``: the panels the tutorial
notebooks draw (data, posteriors, samples, monitoring features and decision boundaries,
online monitoring, sweeps, transfer).
matplotlib is imported on first use."""

from cflow_jax.plots.figures import density_2d, f1_against_k, f1_against_training_demos, f1_by_family, log_likelihood_traces, save
from cflow_jax.plots.tutorials import (
    decision_boundary,
    f1_bars,
    feature_grid,
    feature_scatter,
    gap_box,
    keyframe_sequences,
    lasa_trajectories,
    online_decisions,
    online_executions,
    posterior_path,
    save_readme_image,
    state_samples,
    sweep_scores,
    toy_keyframes,
    training_features,
    transfer_state_means,
)

__all__ = [
    "decision_boundary", "density_2d", "f1_against_k", "f1_against_training_demos", "f1_bars", "f1_by_family", "feature_grid", "feature_scatter", "gap_box",
    "keyframe_sequences", "lasa_trajectories", "log_likelihood_traces", "online_decisions", "online_executions",
    "posterior_path", "save", "save_readme_image", "state_samples", "sweep_scores", "toy_keyframes",
    "training_features", "transfer_state_means",
]
