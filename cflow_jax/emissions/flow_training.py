"""What the two flow families (C-FlowHMM, GenHMM) share for training: settings, optimiser, gradient M-step.

``FlowTrainingConfig`` holds the flow architecture, the gradient M-step, the capacity
search and the EM settings; ``optimizer`` is clipping + AdamW on one flat parameter
vector; ``gradient_steps`` runs the scan of weighted steps (fresh input noise each step,
non-finite steps skipped).
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, ClassVar

import jax
import jax.numpy as jnp
from jax import lax
from jax.flatten_util import ravel_pytree

from cflow_jax.emissions.base import HMMConfig
from cflow_jax.emissions.coupling import ACTIVATIONS
from cflow_jax.emissions.flow_capacity import DEFAULT_LEVELS, check_levels

if TYPE_CHECKING:
    import optax

Array = jax.Array




@dataclasses.dataclass(frozen=True)
class FlowTrainingConfig(HMMConfig):
    """Flow architecture, gradient M-step and EM settings shared by C-FlowHMM and GenHMM.

    Defaults are for the thesis regime (5 to 40 demonstrations of 3 to 9 keyframes, a few
    PCA dimensions), on standardised data.

    num_layers: L coupling layers (4).
    hidden_width: units per conditioner hidden layer (32: few demos, small networks).
    hidden_layers: hidden layers per conditioner (2).
    activation: "tanh" (smooth densities), "relu", "elu" or "gelu".
    scale_bound: |log-scale| of every coupling layer is at most this (1.0).
    learning_rate: Adam step size at the start (5e-3).
    lr_half_life: the step size halves every this many EM iterations (20), down to
        lr_floor * learning_rate (0.05); 0 keeps it constant. The M-step is stochastic
        (input noise), so a decaying step lets the log-likelihood settle and the
        convergence criterion fire.
    m_step_steps: optax steps per EM iteration (20); the optimiser state is carried over
        EM iterations.
    grad_clip: global gradient-norm clip (10).
    weight_decay: decoupled (AdamW) decay of the coupling networks toward the identity
        flow (1e-2): the few-demo regulariser; the Gaussian affine layer is not decayed.
    input_noise: std of Gaussian noise added to the standardised keyframes at every
        gradient step (0.1; 0 turns it off). It keeps states whose keyframes coincide
        from collapsing and smooths the density between the few demonstrations.
    flow_gate: factor on every coupling layer's (s, t) (``flow_capacity``): 1 the flow, 0
        the couplings held at the identity (the family's Gaussian end).
    capacity: "auto" (default): ``cj.fit`` chooses (flow_gate, input_noise, scale_bound,
        weight_decay) among ``capacity_levels`` by the held-out log-likelihood of whole
        demonstrations (``cflow_jax.fitting.capacity``), then refits the chosen level on all demos;
        "fixed": use this config's own values.
    capacity_levels: the candidate levels, tuples (gate, input_noise, scale_bound,
        weight_decay); default ``flow_capacity.DEFAULT_LEVELS``, from the Gaussian end to a
        sharp flow.
    capacity_folds: at most this many folds over the demonstrations (leave-one-demo-out
        when there are fewer demos).
    capacity_patience: the search fits the levels in order and stops once this many levels
        have been clearly worse than the best held-out score before them (more than two
        standard errors of the per-sequence difference below it; a level within the noise
        neither wins nor counts; len(capacity_levels) fits every level).
    EM (overrides HMMConfig): max_iters=100, tol=0.05 nats per demo per iteration,
        window=5, patience=3: the change is averaged over 5 iterations and must stay
        below tol 3 times in a row, which tolerates the noise of the M-step.
    """

    TRAINING_FIELDS: ClassVar[tuple] = HMMConfig.TRAINING_FIELDS + (
        "learning_rate", "lr_half_life", "lr_floor", "m_step_steps", "grad_clip", "weight_decay", "input_noise",
        "capacity", "capacity_levels", "capacity_folds", "capacity_patience",
    )

    max_iters: int = 100
    tol: float = 0.05
    window: int = 5
    patience: int = 3
    num_layers: int = 4
    hidden_width: int = 32
    hidden_layers: int = 2
    activation: str = "tanh"
    scale_bound: float = 1.0
    learning_rate: float = 5e-3
    lr_half_life: float = 20.0
    lr_floor: float = 0.05
    m_step_steps: int = 20
    grad_clip: float = 10.0
    weight_decay: float = 1e-2
    input_noise: float = 0.1
    flow_gate: float = 1.0
    capacity: str = "auto"
    capacity_levels: tuple = DEFAULT_LEVELS
    capacity_folds: int = 5
    capacity_patience: int = 1

    def __post_init__(self):
        super().__post_init__()
        if self.num_layers < 0:
            raise ValueError(f"num_layers must be >= 0; got {self.num_layers}")
        if self.hidden_width < 1 or self.hidden_layers < 1:
            raise ValueError("hidden_width and hidden_layers must be >= 1")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}; got {self.activation!r}")
        if not self.scale_bound > 0:
            raise ValueError(f"scale_bound must be > 0; got {self.scale_bound}")
        if not self.learning_rate > 0 or self.m_step_steps < 1:
            raise ValueError("learning_rate must be > 0 and m_step_steps >= 1")
        if not self.grad_clip > 0:
            raise ValueError(f"grad_clip must be > 0; got {self.grad_clip}")
        if self.lr_half_life < 0 or not 0 < self.lr_floor <= 1:
            raise ValueError("lr_half_life must be >= 0 and lr_floor in (0, 1]")
        if self.weight_decay < 0 or self.input_noise < 0:
            raise ValueError("weight_decay and input_noise must be >= 0")
        if not 0.0 <= self.flow_gate <= 1.0:
            raise ValueError(f"flow_gate must lie in [0, 1]; got {self.flow_gate}")
        if self.capacity not in ("auto", "fixed"):
            raise ValueError(f"capacity must be 'auto' or 'fixed'; got {self.capacity!r}")
        object.__setattr__(self, "capacity_levels", check_levels(self.capacity_levels))
        if not isinstance(self.capacity_folds, int) or isinstance(self.capacity_folds, bool) or self.capacity_folds < 2:
            raise ValueError(f"capacity_folds must be an integer >= 2; got {self.capacity_folds!r}")
        if not isinstance(self.capacity_patience, int) or isinstance(self.capacity_patience, bool) or self.capacity_patience < 1:
            raise ValueError(f"capacity_patience must be an integer >= 1; got {self.capacity_patience!r}")


def optimizer(config: FlowTrainingConfig, decay_mask: Array | None = None, weight_decay=None) -> optax.GradientTransformation:
    """Global-norm clipping, then AdamW, on a FLAT parameter vector (see ``gradient_steps``).

    decay_mask: (P,) 1.0 where weight decay applies (default everywhere). weight_decay: the
    decay factor, may be traced (default config.weight_decay). The same chain as
    ``optax.adamw`` (scale_by_adam, decoupled decay, step size); one vector instead of a
    pytree of small leaves keeps the optimiser at a handful of kernels per step.
    """
    import optax  # here, not at import: a Gaussian HMM never loads it (~0.09 s of start-up)

    lr = config.learning_rate
    if config.lr_half_life > 0:
        lr = optax.exponential_decay(
            init_value=lr,
            transition_steps=config.lr_half_life * config.m_step_steps,
            decay_rate=0.5,
            end_value=config.lr_floor * config.learning_rate,
        )
    wd = config.weight_decay if weight_decay is None else weight_decay

    def decay_update(updates, state, params):
        mask = 1.0 if decay_mask is None else decay_mask
        return updates + wd * mask * params, state

    decay = optax.GradientTransformation(lambda params: optax.EmptyState(), decay_update)
    return optax.chain(optax.clip_by_global_norm(config.grad_clip), optax.scale_by_adam(), decay, optax.scale_by_learning_rate(lr))


def flat_mask(mask_tree) -> Array:
    """A pytree of bool arrays shaped like the parameters -> the (P,) float vector in ``ravel_pytree`` order."""
    return ravel_pytree(jax.tree_util.tree_map(lambda m: jnp.asarray(m, jnp.float32), mask_tree))[0]


def init_optimizer(tx, params):
    return tx.init(ravel_pytree(params)[0])


def gradient_steps(config: FlowTrainingConfig, tx, loss_fn, params, opt_state, x: Array, keys, input_noise=None):
    """config.m_step_steps optimiser steps on loss_fn(params, noisy_x); fresh input noise each step.

    x: (N, D); keys: (N, ...) one PRNG key per point (``em.steps.point_keys``): point n's noise at
    every step is drawn from its own key alone, so a point's noise does not depend on the other
    points of the batch (padding, sequences of weight 0). input_noise: the noise std, may be
    traced (default config.input_noise).
    The optimiser works on the flattened parameters (``opt_state`` from ``init_optimizer``).
    A step whose result is not finite is skipped (parameters and optimiser state kept),
    so no data can turn a model into NaN.
    """
    flat, unravel = ravel_pytree(params)
    flat_loss = lambda v, xb: loss_fn(unravel(v), xb)
    std = config.input_noise if input_noise is None else input_noise
    steps = config.m_step_steps
    if input_noise is None and config.input_noise == 0:
        noise = jnp.zeros((steps, 1, 1), x.dtype)
    else:  # (steps, N, D): one draw per point for all steps
        noise = std * jnp.moveaxis(jax.vmap(lambda k: jax.random.normal(k, (steps, x.shape[-1]), x.dtype))(keys), 1, 0)

    def step(carry, step_noise):
        v, s = carry
        grads = jax.grad(flat_loss)(v, x + step_noise)
        updates, s_new = tx.update(grads, s, v)
        v_new = v + updates
        ok = jnp.all(jnp.isfinite(v_new))
        s_new = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), s_new, s)
        return (jnp.where(ok, v_new, v), s_new), None

    (flat, opt_state), _ = lax.scan(step, (flat, opt_state), noise)
    return unravel(flat), opt_state
