"""The result of a hidden-state sweep, and one member of it as an ordinary model.

A sweep's members are padded to K_max states (``state_mask`` marks each member's own K
active states, the first K); ``select_states`` removes the inactive slots with the
emission family's own ``select_states(config, params, num_states)``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from cflow_jax._utils.host_arrays import take_tree
from cflow_jax.em.start import initial_model
from cflow_jax.emissions import family_of
from cflow_jax.emissions.base import HMMConfig
from cflow_jax.emissions.flow_capacity import level_config
from cflow_jax.model.hmm import HMM

Array = jax.Array

__all__ = ["SweepResult", "pad_states", "select_states"]


@struct.dataclass
class SweepResult:
    """The models of a hidden-state sweep and their scores.

    models: one HMM pytree whose array leaves have leading axes (len(num_states),
        len(seeds)); its config has num_states = K_max and each member's ``state_mask``
        marks its own K active states (the first K).
    train_log_likelihood: (len(num_states), len(seeds)) mean per-demo forward
        log-likelihood of the training demos under each fitted member (data units).
    held_out_log_likelihood: the same on the held-out demos, or None.
    num_states, seeds: the sweep's grid (tuples of int).
    """

    models: HMM
    train_log_likelihood: Array
    held_out_log_likelihood: Array | None
    num_states: tuple = struct.field(pytree_node=False)
    seeds: tuple = struct.field(pytree_node=False)

    @property
    def config(self) -> HMMConfig:
        """The members' shared config (num_states = K_max)."""
        return self.models.config

    @property
    def iterations(self) -> Array:
        """(len(num_states), len(seeds)) int32: EM iterations of each member."""
        return self.models.info.iterations

    @property
    def converged(self) -> Array:
        """(len(num_states), len(seeds)) bool: the convergence criterion (not the cap) stopped it."""
        return self.models.info.converged

    def _index(self, num_states: int, seed: int) -> tuple[int, int]:
        if num_states not in self.num_states:
            raise ValueError(f"num_states={num_states} is not in this sweep; it has {list(self.num_states)}")
        if seed not in self.seeds:
            raise ValueError(f"seed={seed} is not in this sweep; it has {list(self.seeds)}")
        return self.num_states.index(num_states), self.seeds.index(seed)

    def padded_model(self, num_states: int, seed: int) -> HMM:
        """One member as stored: K_max state slots, the first ``num_states`` active."""
        i, j = self._index(num_states, seed)
        return take_tree(self.models, (i, j))

    def model(self, num_states: int, seed: int) -> HMM:
        """One member as an ordinary model with exactly ``num_states`` states (config.num_states = K).

        It scores, samples and saves like the model ``cj.fit`` returns for that K and
        ``key=jax.random.PRNGKey(seed)`` (its ``info.key``); a flow member's config names its
        own capacity (capacity="fixed" at the level its emission carries, as ``cj.fit`` returns it).
        """
        model = _with_own_capacity(select_states(self.padded_model(num_states, seed), num_states))
        return model.replace(info=model.info.replace(key=jax.random.PRNGKey(int(seed))))

    def best(self, by: str = "held_out") -> tuple[int, int]:
        """(num_states, seed) of the member with the highest mean log-likelihood.

        by: "held_out" (needs held-out demos) or "train".
        """
        if by not in ("held_out", "train"):
            raise ValueError(f"by must be 'held_out' or 'train'; got {by!r}")
        scores = self.held_out_log_likelihood if by == "held_out" else self.train_log_likelihood
        if scores is None:
            raise ValueError("this sweep has no held-out scores: pass held_out= to cj.sweep, or use by='train'")
        scores = np.where(np.isfinite(np.asarray(scores)), np.asarray(scores), -np.inf)
        i, j = np.unravel_index(int(np.argmax(scores)), scores.shape)
        return self.num_states[i], self.seeds[j]

    def __repr__(self) -> str:
        return (
            f"SweepResult({type(self.config).__name__}, num_states={list(self.num_states)}, "
            f"seeds={list(self.seeds)}, held_out={self.held_out_log_likelihood is not None})"
        )


def _sliced_model(model: HMM, config: HMMConfig, emission, num_states: int) -> HMM:
    return HMM(
        config=config,
        log_initial=model.log_initial[:num_states],
        log_transition=model.log_transition[:num_states, :num_states],
        log_end=model.log_end[:num_states],
        emission=emission,
        shift=model.shift,
        scale=model.scale,
        state_mask=model.state_mask[:num_states],
        info=model.info,
    )


def select_states(model: HMM, num_states: int) -> HMM:
    """A padded model (its first ``num_states`` states active) as a model with exactly that many states.

    The probabilities lose their inactive rows and columns; the emission parameters lose
    their inactive slots by the family's ``select_states(config, params, num_states)``.
    """
    slots = model.num_states
    mask = np.asarray(model.state_mask)
    if num_states == slots:
        return model
    if not (mask[:num_states].all() and not mask[num_states:].any()):
        raise ValueError(f"the model's active states are not its first {num_states} slots")
    config = model.config.replace(num_states=num_states)
    emission = family_of(model.config).select_states(model.config, model.emission, num_states)
    return _sliced_model(model, config, emission, num_states)


def pad_states(model: HMM, num_slots: int) -> HMM:
    """A model with K states as a padded model of ``num_slots`` >= K state slots, the first K
    active (the inverse of ``select_states``: ``select_states(pad_states(m, n), K)`` is m).

    The inactive slots take -inf initial, end and incoming-transition log-probabilities,
    uniform outgoing transitions over the active states (as a sweep's inactive states) and
    zero emission parameters (finite, never used: their states are masked).
    """
    k, d = model.num_states, model.num_features
    if num_slots == k:
        return model
    config = model.config.replace(num_states=num_slots)
    dtype = model.shift.dtype
    template = jax.eval_shape(lambda: initial_model(config, jax.random.PRNGKey(0), jnp.zeros((num_slots, 2, d), dtype),
                                                    jnp.full((num_slots,), 2, jnp.int32), model.shift, model.scale).emission)
    pad = lambda a, t: a if a.shape == t.shape else jnp.pad(a, [(0, n - m) for m, n in zip(a.shape, t.shape)])
    emission = jax.tree_util.tree_map(pad, model.emission, template)
    extra = num_slots - k
    log_transition = jnp.pad(model.log_transition, ((0, 0), (0, extra)), constant_values=-jnp.inf)
    uniform = jnp.where(jnp.arange(num_slots) < k, -jnp.log(k), -jnp.inf).astype(log_transition.dtype)
    return HMM(
        config=config,
        log_initial=jnp.pad(model.log_initial, (0, extra), constant_values=-jnp.inf),
        log_transition=jnp.concatenate([log_transition, jnp.broadcast_to(uniform, (extra, num_slots))]),
        log_end=jnp.pad(model.log_end, (0, extra), constant_values=-jnp.inf),
        emission=emission,
        shift=model.shift,
        scale=model.scale,
        state_mask=jnp.pad(model.state_mask, (0, extra)),
        info=model.info,
    )


def _with_own_capacity(model: HMM) -> HMM:
    capacity = getattr(model.emission, "capacity", None)
    if capacity is None or not hasattr(model.config, "capacity"):
        return model
    config = model.config.replace(capacity="fixed", **level_config(model.config, capacity.as_level()))
    return model.replace(config=config)
