"""cflow_jax: Conditional Flow HMMs in JAX for goal models learned from keyframe demonstrations."""

from cflow_jax import datasets
from cflow_jax.data import PCA, Demos, load_csv, load_npz, save_csv, save_npz
from cflow_jax.emissions.base import HMMConfig
from cflow_jax.emissions.gaussian import GaussianHMMConfig
from cflow_jax.emissions.flow import CFlowHMMConfig
from cflow_jax.emissions.genhmm import GenHMMConfig
from cflow_jax.em import fit
from cflow_jax.sweep import SweepResult, sweep
from cflow_jax.checkpoint import load, save
from cflow_jax.hmm import (
    HMM,
    FitInfo,
    filtered_posteriors,
    gaussian_hmm,
    log_likelihood,
    log_terminal_probability,
    posteriors,
    sample,
    sample_states,
    terminal_probability,
    viterbi,
)
from cflow_jax import metrics
from cflow_jax.monitor import Monitor, fit_monitor, monitor_features
from cflow_jax.online import monitor_online
from cflow_jax.kfree import KFreeMonitor, fit_kfree_monitor
from cflow_jax.transfer import fine_tune, state_traversal_transfer

__version__ = "0.1.0"
