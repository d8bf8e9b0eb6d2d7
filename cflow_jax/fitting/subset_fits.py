"""One config fitted on several subsets of one set of demos, e.g. a monitor's near-miss models.

A "contrast" monitor fits a model of the goal model's config on the training negatives and on
every fold's (``cflow_jax.monitor.crossfit``). Fitted one by one with ``cj.fit`` each subset
has its own data shape, so on CPU a flow compiles a fit program per subset (measured on LASA
Angle, 2 demos: 6.3 s and 6.0 s of compilation for the full set's and the first fold's model,
0.8 s to run the second fold's). A flow config whose capacity search chose it has a member
program already compiled (``fitting.capacity``: a member is ``cj.fit`` of a level on the
sequences of weight 1, to float rounding); every subset is one member of that program, so the
subsets cost their run time alone where the batch has the search's shape, and one compilation
where it has not. Other configs (the Gaussian HMM's closed-form M-step, k-means starts,
mixtures: their starts draw over the whole batch, so a padded batch would start elsewhere) are
fitted by ``cj.fit``, side by side on the CPU's cores (``map_side_by_side``): first one subset
of every distinct data shape (each compiles its own program, in parallel), then the others
(they run the programs compiled). Measured on LASA Angle (GenHMM-2, 2 training demos, 3
near-miss models per monitor, 12 monitors a unit): a unit's near-miss models 82 s one by one,
38 s side by side; ``make demo`` 842 -> 694 s (docs/baselines.md).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from cflow_jax._utils.side_by_side import map_side_by_side
from cflow_jax.data.demos import Demos
from cflow_jax.data.validation import as_demos, as_key, check_fit_trace, check_num_states, key_data
from cflow_jax.emissions.base import HMMConfig
from cflow_jax.emissions.flow_capacity import LEVEL_FIELDS
from cflow_jax.fitting import capacity, training

__all__ = ["fit_subsets", "runs_as_members"]


def runs_as_members(config: HMMConfig) -> bool:
    """Whether ``fit_subsets`` fits ``config`` through the member program: a flow config with
    capacity="fixed" whose member is its ``cj.fit`` (``capacity.fold_members_are_fits``)."""
    return getattr(config, "capacity", None) == "fixed" and capacity.fold_members_are_fits(config)


def fit_subsets(config: HMMConfig, demos, subsets, key, pad_to: tuple | None = None) -> list:
    """``[cj.fit(config, demos[s], key) for s in subsets]``, each to float rounding.

    demos: Demos (R sequences); subsets: (R,) bool arrays, the sequences each model is fitted on
    (none may be empty); key: an int seed or a PRNGKey; pad_to: (R', T') the batch shape of a
    program compiled before (e.g. the goal model's capacity search on its positives): a smaller
    batch is padded to it (sequences of weight 0, masked keyframes), so that program runs again
    instead of a new one being compiled. Returns one HMM per subset, its ``info.key`` the fit's
    key as ``cj.fit`` sets it.
    """
    demos, key = as_demos(demos), as_key(key)
    subsets = [np.asarray(s, bool) for s in subsets]
    for s in subsets:
        if s.shape != (len(demos),) or not s.any():
            raise ValueError(f"every subset is a non-empty (R,) = ({len(demos)},) bool mask; got {s.shape} with {int(s.sum())} set")
    parts = [demos[np.flatnonzero(s)] for s in subsets]
    for part in parts:
        check_num_states(config.num_states, part)
    if not runs_as_members(config):  # one program per data shape (R, T_max, D)
        return map_side_by_side(lambda part: jax.block_until_ready(training.fit(config, part, key)), parts,
                                program_of=lambda part: tuple(part.x.shape))
    host = Demos(x=np.asarray(demos.x), lengths=np.asarray(demos.lengths))
    if pad_to is not None and len(host) <= pad_to[0] and host.x.shape[1] <= pad_to[1]:
        host, subsets = _padded(host, subsets, *pad_to)
    shared = capacity.shared_data(host)
    level = tuple(getattr(config, f) for f in LEVEL_FIELDS)
    members = [capacity.fold_member(host, s, level, shared["x"].dtype) for s in subsets]
    out = capacity.fit_members(capacity.member_config(config), key, jnp.ones(config.num_states, bool), members, shared,
                               capacity.default_strategy(), compiled=False)
    return [check_fit_trace(model.replace(config=config, info=model.info.replace(key=key_data(key)))) for model, _ in out]


def _padded(host: Demos, subsets: list, num_sequences: int, num_steps: int) -> tuple:
    """host padded to (num_sequences, num_steps): copies of its first sequence (in no subset) and
    masked keyframes; subsets extended with False."""
    extra = num_sequences - len(host)
    x = np.pad(host.x, ((0, 0), (0, num_steps - host.x.shape[1]), (0, 0)))
    x = np.concatenate([x, np.repeat(x[:1], extra, axis=0)])
    lengths = np.concatenate([host.lengths, np.repeat(host.lengths[:1], extra)]).astype(host.lengths.dtype)
    return Demos(x=x, lengths=lengths), [np.concatenate([s, np.zeros(extra, bool)]) for s in subsets]
