"""Where EM starts: the standardisation of the data and a first model from initial responsibilities.

The data are standardised once (per-feature mean and scale of the valid keyframes); the
starting responsibilities are a left-to-right split of every sequence ("segments") or a
k-means of the keyframes ("kmeans"), followed by one closed-form M-step and the emission
family's own ``init_params``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from cflow_jax._utils.fit_compile import fit_jit
from cflow_jax.data.demos import Demos, length_mask
from cflow_jax.data.validation import check_feature_dim
from cflow_jax.em.steps import Statistics, closed_form_probabilities
from cflow_jax.emissions import family_of
from cflow_jax.emissions.base import HMMConfig
from cflow_jax.emissions.kmeans import weighted_kmeans
from cflow_jax.model.hmm import HMM

Array = jax.Array


def fit_standardizer(demos: Demos) -> tuple[Array, Array]:
    """Mean and scale of the valid keyframes, (D,) each; constant features get scale 1."""
    x = np.asarray(demos.x, np.float64)
    valid = length_mask(np.asarray(demos.lengths), x.shape[1])  # demos.mask, without a jax op
    points = x[valid]
    mean = points.mean(axis=0)
    std = points.std(axis=0)
    std = np.where(std > 1e-8 * (1.0 + np.abs(mean)), std, 1.0)
    dtype = demos.x.dtype
    return jnp.asarray(mean, dtype), jnp.asarray(std, dtype)


def segment_responsibilities(lengths: Array, num_states: int, max_length: int, num_active=None) -> Array:
    """Left-to-right split: step t of a length-L sequence goes to state round(t (K-1) / (L-1)).

    Shapes: (R,) -> (R, T_max, num_states) one-hot, zero on padding. K = num_active (may be
    traced; default num_states) uses the first K states. (floor(tK/L) would leave the last
    states empty when L < K, the usual case for 5-8 keyframes and K up to 9.)
    """
    num_active = num_states if num_active is None else num_active
    t = jnp.arange(max_length)[None, :]
    denom = jnp.maximum(lengths[:, None] - 1, 1)
    state = jnp.round(t * (num_active - 1) / denom).astype(jnp.int32)
    state = jnp.clip(state, 0, num_active - 1)
    onehot = jax.nn.one_hot(state, num_states)
    return jnp.where((t < lengths[:, None])[:, :, None], onehot, 0.0)


def kmeans_responsibilities(key, x: Array, mask: Array, num_states: int, state_mask=None, iters: int = 20) -> Array:
    """Hard k-means (k-means++ seeding) on the valid keyframes. (R, T, D), (R, T) -> (R, T, K).

    Only centres where state_mask (K,) is True are used.
    """
    points = x.reshape(-1, x.shape[-1])
    valid = mask.reshape(-1)
    _, assignment = weighted_kmeans(key, points, valid.astype(points.dtype), num_states, state_mask, iters)
    return (assignment * valid[:, None]).reshape(*mask.shape, num_states)


def initial_model(
    config: HMMConfig, key, z: Array, lengths: Array, shift: Array, scale: Array, state_mask: Array | None = None, seq_weights: Array | None = None
) -> HMM:
    """A starting model: initial responsibilities (segments or k-means) and one closed-form M-step.

    seq_weights: optional (R,) sequence weights (see ``e_step``)."""
    family = family_of(config)
    k = config.num_states
    state_mask = jnp.ones(k, bool) if state_mask is None else state_mask
    mask = length_mask(lengths, z.shape[1])
    if seq_weights is not None:
        mask = mask & (seq_weights[:, None] > 0)
    k_init, k_emission = jax.random.split(key)
    if config.init == "kmeans":
        resp = kmeans_responsibilities(k_init, z, mask, k, state_mask)
    else:
        # Active states come first (sweeps pad with inactive states at the end).
        resp = segment_responsibilities(lengths, k, z.shape[1], jnp.sum(state_mask))
    resp = resp.astype(z.dtype) * state_mask
    if seq_weights is not None:
        resp = resp * seq_weights.astype(z.dtype)[:, None, None]
    stats = Statistics(jnp.zeros((), z.dtype), resp, jnp.einsum("rtj,rtk->jk", resp[:, :-1], resp[:, 1:]))
    log_initial, log_transition, log_end = closed_form_probabilities(config, stats, lengths, state_mask)
    emission = family.init_params(config, k_emission, z.reshape(-1, z.shape[-1]), resp.reshape(-1, k))
    return HMM(config, log_initial, log_transition, log_end, emission, shift, scale, state_mask)


# One compiled program instead of op-by-op dispatch: about 1 s less of a cold fit.
_initial_model_jit = fit_jit(initial_model, static_argnums=0)


@jax.jit
def standardized(x, shift, scale, mask):
    """(x - shift) / scale on the valid steps, 0 on padding. (R, T, D), (D,), (D,), (R, T) -> (R, T, D)."""
    return jnp.where(mask[..., None], (x - shift) / scale, 0.0)


_standardized = standardized


def starting_model(config: HMMConfig, demos: Demos, key, init_model: HMM | None):
    """The model EM starts from and the standardised data (R, T, D). key: the fit's key (its first half initialises).

    init_model: continue from this model (its standardisation is kept) instead of initialising."""
    k_init = jax.random.split(key)[0]
    if init_model is None:
        shift, scale = fit_standardizer(demos)
        z = standardized(demos.x, shift, scale, demos.mask)
        return _initial_model_jit(config, k_init, z, demos.lengths, shift, scale), z
    check_feature_dim(init_model.num_features, demos)
    if init_model.num_states != config.num_states:
        raise ValueError(f"init_model has {init_model.num_states} states but config asks for {config.num_states}")
    model = init_model.replace(config=config, info=None)
    z = standardized(jnp.asarray(demos.x, model.shift.dtype), model.shift, model.scale, demos.mask)
    return model, z
