"""Starting a C-FlowHMM where a fitted Gaussian HMM ends (a model-level step above the emissions).

``from_gaussian_hmm`` builds a C-FlowHMM equal to a fitted Gaussian HMM (its affine layer
holds the Gaussian, couplings at the identity); ``fit_from_gaussian`` fits the Gaussian HMM
and continues EM from it.
"""

from __future__ import annotations

import jax

from cflow_jax.data.validation import as_key
from cflow_jax.fitting.training import fit
from cflow_jax.emissions import coupling
from cflow_jax.emissions.flow import CFlowHMMConfig, CFlowParams, affine_from_gaussian
from cflow_jax.emissions.flow_capacity import capacity_from_config
from cflow_jax.emissions.gaussian import GaussianHMMConfig
from cflow_jax.model.hmm import HMM


def from_gaussian_hmm(config: CFlowHMMConfig, gaussian_model, key=None):
    """A C-FlowHMM equal to a fitted Gaussian HMM: same initial, transition and end
    probabilities, standardisation and state mask; the affine layer holds its means and
    covariances (of any covariance type: the layer is full, so EM may leave the type);
    couplings at the identity (hidden weights drawn from key).

    Continue with ``cj.fit(config, demos, key, init_model=model)``. config.base must be
    "gaussian_init" and config.num_states the Gaussian model's.
    """
    if not isinstance(config, CFlowHMMConfig) or config.base != "gaussian_init":
        raise ValueError("from_gaussian_hmm needs a CFlowHMMConfig with base='gaussian_init'")
    if config.base_components != 1:
        raise ValueError(
            "from_gaussian_hmm needs base_components=1 (a mixture base is started from the data: use cj.fit)"
        )
    if not isinstance(gaussian_model.config, GaussianHMMConfig):
        raise ValueError(f"gaussian_model must be a Gaussian HMM; got a {type(gaussian_model.config).__name__} model")
    if gaussian_model.num_states != config.num_states:
        raise ValueError(f"gaussian_model has {gaussian_model.num_states} states but config asks for {config.num_states}")
    key = as_key(key)
    g = gaussian_model.emission
    k, d = g.means.shape
    couplings = coupling.init_couplings(key, d, k, config.num_layers, config.hidden_width, config.hidden_layers, g.means.dtype)
    emission = CFlowParams(
        couplings=couplings,
        affine=affine_from_gaussian(config, g.means, g.scale_trils),
        capacity=capacity_from_config(config, g.means.dtype),
    )
    return HMM(
        config=config,
        log_initial=gaussian_model.log_initial,
        log_transition=gaussian_model.log_transition,
        log_end=gaussian_model.log_end,
        emission=emission,
        shift=gaussian_model.shift,
        scale=gaussian_model.scale,
        state_mask=gaussian_model.state_mask,
    )


def fit_from_gaussian(config: CFlowHMMConfig, demos, key=None, gaussian_config=None, **fit_kwargs):
    """Fits a Gaussian HMM, then continues EM with the C-FlowHMM started from it.

    gaussian_config: default GaussianHMMConfig with config's num_states, init,
        pseudo_count, min_covar and covariance_prior (covariance_type "full"; pass one
        with another type to start from it). fit_kwargs go to the flow fit.
    Returns the fitted C-FlowHMM; its info.trace[0] is the Gaussian HMM's log-likelihood.
    """
    key = as_key(key)
    k_gauss, k_init, k_flow = jax.random.split(key, 3)
    if gaussian_config is None:
        gaussian_config = GaussianHMMConfig(
            num_states=config.num_states,
            init=config.init,
            pseudo_count=config.pseudo_count,
            min_covar=config.min_covar,
            covariance_prior=config.covariance_prior,
        )
    gaussian_model = fit(gaussian_config, demos, k_gauss)
    return fit(config, demos, k_flow, init_model=from_gaussian_hmm(config, gaussian_model, k_init), **fit_kwargs)
