"""How flexible a flow emission is, as traced values carried in its parameters.

A flow's capacity is set by four numbers. They live in the emission parameters
(``FlowCapacity``, scalar leaves excluded from the gradient), not in the static config, so
that models that differ only in capacity share one compiled program and can be fitted
side by side under ``vmap`` (``cflow_jax.fitting.capacity`` chooses among levels that way):

gate: multiplies every coupling layer's log-scale and shift. 1 is the RealNVP flow; 0 holds
    the couplings at the identity whatever their weights, and the C-FlowHMM's
    Gaussian-initialised affine layer is then updated in closed form (the Gaussian M-step):
    the model IS a Gaussian HMM, the zero-capacity end of the path.
input_noise: std of the Gaussian noise added to the standardised keyframes at every
    gradient step (smooths the density between the few demonstrations).
scale_bound: |log-scale| of each coupling layer is at most this (how far one layer may
    contract or stretch a direction).
weight_decay: decoupled decay of the coupling networks toward the identity flow.

A *level* is a tuple (gate, input_noise, scale_bound, weight_decay); ``DEFAULT_LEVELS`` is
the path the C-FlowHMM searches by default, from the Gaussian HMM to the most flexible flow.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

Array = jax.Array

LEVEL_FIELDS = ("flow_gate", "input_noise", "scale_bound", "weight_decay")
"""The config fields a capacity level sets, in the order of a level tuple."""

DEFAULT_LEVELS: tuple[tuple[float, float, float, float], ...] = (
    (0.0, 0.0, 1.0, 1e-2),  # the Gaussian HMM (couplings held at the identity)
    (1.0, 0.3, 1.0, 1e-2),  # a smooth flow: large input noise
    (1.0, 0.1, 1.0, 1e-2),  # the fixed setting used before capacity was chosen
    (1.0, 0.05, 3.0, 1e-2),  # a sharp flow: little noise, each layer may scale by e^3
)


@struct.dataclass
class FlowCapacity:
    """The four capacity numbers of a flow emission, each a () array (see the module docstring)."""

    gate: Array
    input_noise: Array
    scale_bound: Array
    weight_decay: Array

    def as_level(self) -> tuple[float, float, float, float]:
        """(gate, input_noise, scale_bound, weight_decay) as Python floats (one model, not a stack)."""
        return tuple(float(np.asarray(v)) for v in (self.gate, self.input_noise, self.scale_bound, self.weight_decay))


def capacity_from_config(config, dtype) -> FlowCapacity:
    """The FlowCapacity of a config's own fields (flow_gate, input_noise, scale_bound, weight_decay)."""
    return capacity_from_level(tuple(getattr(config, f, 1.0) for f in LEVEL_FIELDS), dtype)


def capacity_from_level(level, dtype) -> FlowCapacity:
    """FlowCapacity from a level tuple (gate, input_noise, scale_bound, weight_decay); entries may be arrays."""
    return FlowCapacity(*(jnp.asarray(v, dtype) for v in level))


def level_config(config, level) -> dict:
    """{field: value} that sets a config to a level: ``config.replace(**level_config(config, level))``."""
    return {f: float(v) for f, v in zip(LEVEL_FIELDS, level) if hasattr(config, f)}


def describe_level(level) -> str:
    """A capacity level in words: a gate of 0 is "the flow is the identity: a Gaussian HMM"."""
    gate, noise, bound, decay = (float(v) for v in level)
    if gate == 0.0:
        return "the flow is the identity: a Gaussian HMM"
    return f"a RealNVP flow (gate {gate:g}, input noise {noise:g}, scale bound {bound:g}, weight decay {decay:g})"


def check_levels(levels) -> tuple[tuple[float, float, float, float], ...]:
    """Validated levels as a tuple of 4-tuples of floats; ValueError says what is wrong."""
    try:
        levels = tuple(tuple(float(v) for v in level) for level in levels)
    except TypeError:
        raise ValueError("capacity_levels must be a sequence of (gate, input_noise, scale_bound, weight_decay) tuples") from None
    if not levels:
        raise ValueError("capacity_levels is empty: give at least one (gate, input_noise, scale_bound, weight_decay)")
    for level in levels:
        if len(level) != 4:
            raise ValueError(f"a capacity level is (gate, input_noise, scale_bound, weight_decay); got {level}")
        gate, noise, bound, decay = level
        if not (0.0 <= gate <= 1.0) or noise < 0 or not bound > 0 or decay < 0:
            raise ValueError(f"capacity level {level}: need 0 <= gate <= 1, input_noise >= 0, scale_bound > 0, weight_decay >= 0")
    return levels
