"""The C-FlowHMM's config: its base, mixture base and Gaussian start (flow settings in ``flow_training``)."""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

from cflow_jax.emissions.flow_training import FlowTrainingConfig

BASES = ("gaussian_init", "standard")


@dataclasses.dataclass(frozen=True)
class CFlowHMMConfig(FlowTrainingConfig):
    """C-FlowHMM. Flow, training and EM settings: see ``FlowTrainingConfig``.

    base: "gaussian_init" (a state-conditioned affine layer started from the Gaussian
        moments, default) or "standard" (standard-normal base only, as in the thesis).
    base_components: M, Gaussians in each state's base distribution (1: the unimodal base
        above; M > 1: a learned mixture of M diagonal Gaussians per state in the flow-output
        space, after the affine layer if there is one, so that one state can cover
        disjoint clusters). Its component stds have the floor min_scale.
    min_covar, covariance_prior: floor and identity prior of the Gaussian moments that
        start the affine layer (as in GaussianHMMConfig).
    min_scale: the smallest std (standardised units) the affine layer can express; must
        be below sqrt(min_covar) so that every Gaussian start is representable exactly.
    Capacity (flow_gate, capacity, capacity_levels, capacity_folds, capacity_patience): see
    ``FlowTrainingConfig``; here flow_gate = 0 holds the couplings at the identity and fits
    the affine layer in closed form, i.e. exactly a Gaussian HMM (needs base="gaussian_init");
    with base="standard" levels whose gate is below 1 are not searched.
    """

    TRAINING_FIELDS: ClassVar[tuple] = FlowTrainingConfig.TRAINING_FIELDS + ("min_covar", "covariance_prior")

    base: str = "gaussian_init"
    base_components: int = 1
    min_covar: float = 1e-3
    covariance_prior: float = 1.0
    min_scale: float = 1e-2

    def __post_init__(self):
        super().__post_init__()
        if self.base not in BASES:
            raise ValueError(f"base must be one of {BASES}; got {self.base!r}")
        if not isinstance(self.base_components, int) or isinstance(self.base_components, bool) or self.base_components < 1:
            raise ValueError(f"base_components must be an integer >= 1; got {self.base_components!r}")
        if self.min_covar < 0 or self.covariance_prior < 0:
            raise ValueError("min_covar and covariance_prior must be >= 0")
        if not self.min_scale > 0 or (self.min_covar > 0 and self.min_scale >= math.sqrt(self.min_covar)):
            raise ValueError(f"min_scale must lie in (0, sqrt(min_covar)); got {self.min_scale}")
        if self.base == "standard" and self.flow_gate < 1.0:
            raise ValueError("flow_gate below 1 needs base='gaussian_init' (the standard base has no affine layer to fall back to)")
