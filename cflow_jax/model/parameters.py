"""A fitted model's emission parameters in the data's units (``cj.emission_parameters``).

Models store their emissions on standardised data z = (x - shift) / scale. This module
reads them back as plain numpy arrays, converted to the user's units where the
parameter has units:

* Gaussian HMM: the state means and covariances (full matrices for every covariance type),
  mean_x = mean_z * scale + shift, cov_x = diag(scale) cov_z diag(scale).
* C-FlowHMM with ``base="gaussian_init"``: the state-conditioned affine layer
  z_0 = P_k (z - mu_k) before the couplings is the Gaussian N(mu_k, (P_k^T P_k)^{-1}) in
  standardised units (the state's whole emission while the couplings are the identity),
  returned as data-unit "means" and "covariances" like the Gaussian HMM's.
* The coupling networks (C-FlowHMM) and the per-state flows (GenHMM) act on standardised
  data: their weights are returned as they are, with the "shift" and "scale" that map the
  data to their input.
"""

from __future__ import annotations

import numpy as np

__all__ = ["emission_parameters"]


def _coupling_dict(params, select=None) -> dict:
    out = {name: np.asarray(value, np.float64) for name, value in params._asdict().items()}
    if select is not None:
        out = {name: value[select] for name, value in out.items()}
    return out


def _to_data_units(means_z: np.ndarray, covs_z: np.ndarray, shift: np.ndarray, scale: np.ndarray):
    """(K, D), (K, D, D) standardised -> data units (float64)."""
    means = means_z * scale + shift
    covs = covs_z * scale[None, :, None] * scale[None, None, :]
    return means, 0.5 * (covs + np.swapaxes(covs, -1, -2))


def _gaussian(model, active, shift, scale) -> dict:
    g = model.emission
    means_z = np.asarray(g.means, np.float64)[active]
    trils = np.asarray(g.scale_trils, np.float64)[active]
    means, covs = _to_data_units(means_z, trils @ np.swapaxes(trils, -1, -2), shift, scale)
    return {"covariance_type": model.config.covariance_type, "means": means, "covariances": covs}


def _cflow(model, active, shift, scale) -> dict:
    from cflow_jax.emissions.flow import mixture_log_scales, precision_factors

    config, params = model.config, model.emission
    out = {"base": config.base, "couplings": _coupling_dict(params.couplings)}
    if params.affine is not None:
        prec, _ = precision_factors(config, params.affine)
        prec = np.asarray(prec, np.float64)[active]
        eye = np.broadcast_to(np.eye(prec.shape[-1]), prec.shape)
        chol = np.linalg.solve(prec, eye)  # P^{-1}: lower triangular, cov = P^{-1} P^{-T}
        covs_z = chol @ np.swapaxes(chol, -1, -2)
        means_z = np.asarray(params.affine.means, np.float64)[active]
        out["means"], out["covariances"] = _to_data_units(means_z, covs_z, shift, scale)
    if params.mixture is not None:
        mix = params.mixture
        logits = np.asarray(mix.logits, np.float64)[active]
        weights = np.exp(logits - logits.max(-1, keepdims=True))
        out["mixture"] = {
            "weights": weights / weights.sum(-1, keepdims=True),
            "means": np.asarray(mix.means, np.float64)[active],
            "scales": np.exp(np.asarray(mixture_log_scales(config, mix), np.float64))[active],
        }
    return out


def _genhmm(model, active, shift, scale) -> dict:
    params = model.emission
    return {
        "weights": np.exp(np.asarray(params.log_weights, np.float64))[active],
        "flows": _coupling_dict(params.flows, active),
    }


def emission_parameters(model) -> dict:
    """Each state's emission parameters, as numpy float64 arrays, for the active states only.

    Every kind: "kind" ("gaussian", "cflow" or "genhmm"), "shift" and "scale" (D,), the
    standardisation z = (x - shift) / scale the model works on.
    Gaussian HMM: "covariance_type", "means" (K, D) and "covariances" (K, D, D) in the data's
        units, whatever the type (as hmmlearn's ``covars_``); the type holds in standardised
        units, so a "spherical" state is diagonal in the data's units, with variances
        proportional to scale**2 ("diag" stays diagonal, "tied" stays shared).
    C-FlowHMM: "base"; "couplings", a dict of the coupling layers' weights (CouplingParams
        field -> array with a leading layer axis; they act on standardised units after the
        affine layer); with base="gaussian_init" also "means" (K, D) and "covariances"
        (K, D, D), the affine layer's Gaussian in data units (covariance
        diag(scale) (P_k^T P_k)^{-1} diag(scale)); with base_components = M > 1 also
        "mixture": {"weights" (K, M), "means" (K, M, D), "scales" (K, M, D)} of the base
        mixture in flow-output units.
    GenHMM: "weights" (K, M) mixture weights and "flows", the K x M flows' weights
        (CouplingParams field -> array with leading (K, M) axes, standardised units).
    """
    from cflow_jax.emissions.flow import CFlowHMMConfig
    from cflow_jax.emissions.gaussian import GaussianHMMConfig
    from cflow_jax.emissions.genhmm import GenHMMConfig
    from cflow_jax.model.hmm import HMM

    if not isinstance(model, HMM):
        raise ValueError(f"model must be a fitted HMM (cj.fit, cj.load, cj.gaussian_hmm); got {type(model).__name__}")
    active = np.asarray(model.state_mask, bool)
    shift = np.asarray(model.shift, np.float64)
    scale = np.asarray(model.scale, np.float64)
    readers = (
        (GaussianHMMConfig, "gaussian", _gaussian),
        (CFlowHMMConfig, "cflow", _cflow),
        (GenHMMConfig, "genhmm", _genhmm),
    )
    for cls, kind, read in readers:
        if isinstance(model.config, cls):
            return {"kind": kind, "shift": shift, "scale": scale, **read(model, active, shift, scale)}
    raise ValueError(f"emission_parameters does not know the model kind {type(model.config).__name__}")
