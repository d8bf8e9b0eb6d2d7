"""The per-state Gaussians that State Traversal moves, read from and written back to a model.

A Gaussian HMM's states are its emissions. A C-FlowHMM with the Gaussian-initialised base
(``base="gaussian_init"``, one base component) has a per-state Gaussian too: its affine
layer z_0 = P_k (x - mu_k) is N(mu_k, P_k^-1 P_k^-T) before the couplings. State Traversal
of such a source moves that affine layer (the couplings are kept; a new state's coupling
code row is copied from the source state nearest to it), which goes beyond the thesis'
Gaussian-only algorithm: the traversal's threshold and updates see the Gaussian part only.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from cflow_jax.emissions.flow import CFlowHMMConfig, CFlowParams, affine_from_gaussian, precision_factors
from cflow_jax.emissions.gaussian import GaussianHMMConfig, GaussianParams
from cflow_jax.model.hmm import HMM

__all__ = ["check_traversable", "covariance_type_of", "state_gaussians", "with_state_gaussians"]


def check_traversable(model) -> None:
    """ValueError unless ``model`` has per-state Gaussians to move (module docstring)."""
    if not isinstance(model, HMM):
        raise ValueError(f"source_model must be an HMM; got {type(model).__name__}")
    if isinstance(model.config, GaussianHMMConfig) and isinstance(model.emission, GaussianParams):
        return
    if isinstance(model.config, CFlowHMMConfig) and isinstance(model.emission, CFlowParams):
        if model.emission.affine is not None and model.emission.mixture is None:
            return
    raise ValueError(
        "state_traversal_transfer needs a Gaussian HMM source or a C-FlowHMM with base='gaussian_init' and "
        f"base_components=1 (its states are Gaussians to move); got a {type(model.config).__name__} model: "
        "use cj.fine_tune for other kinds"
    )


def covariance_type_of(model: HMM) -> str:
    """The covariance type of the per-state Gaussians: the Gaussian HMM's, "full" for a C-FlowHMM's affine layer."""
    return model.config.covariance_type if isinstance(model.config, GaussianHMMConfig) else "full"


def state_gaussians(model: HMM) -> tuple[np.ndarray, np.ndarray]:
    """The active states' means (K, D) and covariances (K, D, D), standardised units, float64."""
    active = np.asarray(model.state_mask)
    if isinstance(model.emission, GaussianParams):
        means = np.asarray(model.emission.means, np.float64)
        covs = np.asarray(model.emission.covariances, np.float64)
    else:
        prec, _ = precision_factors(model.config, model.emission.affine)
        chol = np.linalg.inv(np.asarray(prec, np.float64))  # L = P^-1, lower triangular
        means = np.asarray(model.emission.affine.means, np.float64)
        covs = chol @ np.swapaxes(chol, -1, -2)
    return means[active], covs[active]


def with_state_gaussians(model: HMM, means: np.ndarray, scale_trils: np.ndarray):
    """(config, emission) of ``model``'s kind with K' >= K states holding these Gaussians.

    means: (K', D), scale_trils: (K', D, D) lower Cholesky factors, standardised units; the
    first K rows are the model's active states in order."""
    dtype = model.shift.dtype
    k_new = means.shape[0]
    config = model.config.replace(num_states=k_new)
    means_j, trils_j = jnp.asarray(means, dtype), jnp.asarray(scale_trils, dtype)
    if isinstance(model.emission, GaussianParams):
        return config, GaussianParams(means_j, trils_j)
    active = np.flatnonzero(np.asarray(model.state_mask))
    # every new state takes the coupling code row of the nearest (traversed) source state
    nearest = np.argmin(np.sum((means[len(active):, None, :] - means[None, : len(active), :]) ** 2, -1), axis=1)
    rows = np.r_[active, active[nearest]].astype(int)
    couplings = model.emission.couplings._replace(c_in=model.emission.couplings.c_in[..., rows, :])
    emission = model.emission.replace(couplings=couplings, affine=affine_from_gaussian(config, means_j, trils_j))
    return config, emission
