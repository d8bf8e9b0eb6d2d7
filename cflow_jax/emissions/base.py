"""What every emission family shares: the EM settings of its config and the plug-in interface.

An emission family is a module that defines a frozen config dataclass (a subclass of
``HMMConfig``) and these pure functions, all on *standardised* data:

``init_params(config, key, x, weights) -> params``
    x: (N, D) valid keyframes; weights: (N, K) initial state responsibilities.
``log_prob(config, params, x) -> (..., K)``
    x: (..., D); log p(x | s = k) for every state at once.
``init_optimizer(config, params) -> opt_state``
    state carried across EM iterations (an empty tuple for closed-form M-steps).
``m_step(config, params, opt_state, x, weights, keys) -> (params, opt_state)``
    x: (N, D), weights: (N, K) posteriors, zero on padding; keys: (N, ...) one PRNG key per
    point (``em.steps.point_keys``), so random draws of a point do not depend on the batch.
``sample(config, params, key, states) -> (N, D)``
    one draw from p(x | s) for each entry of states (N,) int.
``select_states(config, params, num_states) -> params``
    the parameters of the first num_states of config.num_states state slots (how one
    member of a sweep, padded to K_max states, becomes a model with exactly K states).

inference/sequential.py and em/loop.py see an emission only through these functions.
"""

from __future__ import annotations

import copy
import dataclasses
import numbers
from typing import Any, Callable, ClassVar, NamedTuple


@dataclasses.dataclass(frozen=True)
class HMMConfig:
    """EM settings shared by every model kind.

    num_states: K, the number of hidden states.
    max_iters: cap on EM iterations.
    tol: convergence tolerance on the change of the (smoothed) mean per-demo forward
        log-likelihood between EM iterations (thesis 5.7).
    window: the change is measured between moving averages over this many iterations
        (1 = the thesis' plain difference); larger windows tolerate noisy M-steps.
    patience: stop only after this many consecutive iterations below tol.
    pseudo_count: Dirichlet pseudo-count added to the initial, transition and end counts,
        so that a state that no data reaches keeps finite probabilities.
    init: "segments" (each sequence split left to right into K segments) or "kmeans".
    inference: the E-step's forward-backward, "sequential" (a scan over time) or "parallel"
        (associative scans, ``inference.parallel``: for long sequences on an accelerator).

    Two class-level field lists say which settings shape which compiled program:
    STOPPING_FIELDS are traced values of the EM program (``em.StoppingRule``), and
    TRAINING_FIELDS (subclasses extend it) are read only while fitting, never by scoring,
    sampling or state selection; ``canonical`` sets them to their defaults so that models
    differing only there share one program.
    """

    STOPPING_FIELDS: ClassVar[tuple] = ("tol", "window", "patience")
    TRAINING_FIELDS: ClassVar[tuple] = ("max_iters", "tol", "window", "patience", "pseudo_count", "init", "inference")

    num_states: int
    max_iters: int = 100
    tol: float = 1e-3
    window: int = 1
    patience: int = 1
    pseudo_count: float = 1e-2
    init: str = "segments"
    inference: str = "sequential"

    def __post_init__(self):
        # numpy integers (np.int64(5)) become Python ints: configs stay hashable and JSON-able.
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if isinstance(value, numbers.Integral) and not isinstance(value, bool) and type(value) is not int:
                object.__setattr__(self, field.name, int(value))
        if not isinstance(self.num_states, int) or isinstance(self.num_states, bool) or self.num_states < 1:
            raise ValueError(f"num_states must be an integer >= 1; got {self.num_states!r}")
        if self.max_iters < 1:
            raise ValueError(f"max_iters must be >= 1; got {self.max_iters}")
        if self.tol < 0:
            raise ValueError(f"tol must be >= 0; got {self.tol}")
        if self.window < 1 or self.patience < 1:
            raise ValueError("window and patience must be >= 1")
        if self.pseudo_count < 0:
            raise ValueError(f"pseudo_count must be >= 0; got {self.pseudo_count}")
        if self.init not in ("segments", "kmeans"):
            raise ValueError(f"init must be 'segments' or 'kmeans'; got {self.init!r}")
        if self.inference not in ("sequential", "parallel"):
            raise ValueError(f"inference must be 'sequential' or 'parallel'; got {self.inference!r}")

    @property
    def chooses_capacity(self) -> bool:
        """Whether ``cj.fit`` chooses this model's capacity on held-out demos (flow kinds with capacity="auto")."""
        return getattr(self, "capacity", "fixed") == "auto"

    def replace(self, **changes) -> "HMMConfig":
        return dataclasses.replace(self, **changes)

    def canonical(self, fields) -> "HMMConfig":
        """A copy with ``fields`` at their class defaults: the key of a compiled program, not a
        config to fit with (not validated again: the defaults may not suit the other fields)."""
        out = copy.copy(self)
        defaults = {f.name: f.default for f in dataclasses.fields(self)}
        for name in fields:
            object.__setattr__(out, name, defaults[name])
        return out


class EmissionFamily(NamedTuple):
    """The six functions of an emission family (see the module docstring); all required."""

    init_params: Callable[..., Any]
    log_prob: Callable[..., Any]
    init_optimizer: Callable[..., Any]
    m_step: Callable[..., Any]
    sample: Callable[..., Any]
    select_states: Callable[..., Any]
