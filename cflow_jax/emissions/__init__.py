"""Emission families and the registry that maps a config class to its family."""

from __future__ import annotations

from cflow_jax.emissions import flow, gaussian, genhmm
from cflow_jax.emissions.base import EmissionFamily, HMMConfig

_REGISTRY: dict[type, EmissionFamily] = {
    gaussian.GaussianHMMConfig: gaussian.FAMILY,
    flow.CFlowHMMConfig: flow.FAMILY,
    genhmm.GenHMMConfig: genhmm.FAMILY,
}


def family_of(config: HMMConfig) -> EmissionFamily:
    """The emission family of a config instance."""
    for cls in type(config).__mro__:
        if cls in _REGISTRY:
            return _REGISTRY[cls]
    raise ValueError(f"no emission family is registered for {type(config).__name__}")


def register(config_cls: type, family: EmissionFamily) -> None:
    """Adds an emission family (one line per family)."""
    _REGISTRY[config_cls] = family
