"""Transfer of a goal model from a source skill to a target skill with few demonstrations.

``state_traversal_transfer`` (thesis Algorithm 1, Gaussian HMMs; beyond the thesis also a
C-FlowHMM through its Gaussian affine layer, ``cflow_jax.transfer.traversable``): walk the target
keyframes through the source model's states, moving the state that explains a keyframe
toward it or adding a new state where none does, then fix the emissions and learn the
initial, transition and end probabilities by Baum-Welch.

Three changes to the thesis' algorithm, all switchable back to it:
  * A threshold in the data's units (``coverage``, default 0.99999): a keyframe is explained
    when its log-density reaches what the broadest source state gives on its ``coverage``
    contour (``transfer.traversal.default_log_prob_threshold``).
  * A covariance floor (``covariance_floor``, default 0.75): the update
    Z <- (1 - alpha) Z + alpha d d^T shrinks a state by (1 - alpha) in every direction the
    keyframe offset d does not touch, so after a few updates the next keyframe no longer
    reaches the state and opens a new one (measured: 5 source states grew to 9.7 on one
    target demo). Every state's covariance is kept >= floor x its reference covariance
    (the source covariance, or the one a new state opened with) in the Loewner order:
    eigenvalues of L^-1 Z L^-T (R = L L^T the reference) are raised to the floor.
    ``covariance_floor=0`` is the thesis' update.
  * ``transitions="drop"`` (default) is the thesis: the source's initial, transition and
    end probabilities are dropped and Baum-Welch starts from uniform ones; "mix" starts
    from ``SOURCE_WEIGHT`` x the source's (zero on new states) + the rest uniform.

``fine_tune`` (any model kind, C-FlowHMM in particular): continue EM on the target demos
from the source model's parameters, keeping the source's standardisation.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from cflow_jax import em
from cflow_jax.data.validation import as_demos, as_key, check_feature_dim, check_fit_trace, check_int
from cflow_jax.model.hmm import HMM
from cflow_jax.transfer.traversable import check_traversable, covariance_type_of, state_gaussians, with_state_gaussians
from cflow_jax.transfer.traversal import (
    DEFAULT_COVARIANCE_FLOOR,
    DEFAULT_COVERAGE,
    TraversalResult,
    default_log_prob_threshold,
    structured_covariance,
    traverse_states,
)

__all__ = [
    "DEFAULT_COVARIANCE_FLOOR",
    "DEFAULT_COVERAGE",
    "TraversalResult",
    "default_log_prob_threshold",
    "fine_tune",
    "state_traversal_transfer",
    "traverse_source_states",
    "traverse_states",
]

SOURCE_WEIGHT = 0.5
"""With ``transitions="mix"``: starting probabilities of the transferred model's Baum-Welch
take this share from the source model (zero on the new states) and the rest uniform over
all states, so that every probability starts positive (EM never revives a zero)."""

TRANSITIONS = ("drop", "mix")


def _mixed_log_probs(source_probs: np.ndarray, size: int) -> np.ndarray:
    """log of SOURCE_WEIGHT * (source, zero-padded to size) + (1 - SOURCE_WEIGHT) * uniform, last axis."""
    pad = [(0, 0)] * (source_probs.ndim - 1) + [(0, size - source_probs.shape[-1])]
    padded = np.pad(source_probs, pad)
    padded = padded / padded.sum(axis=-1, keepdims=True)
    return np.log(SOURCE_WEIGHT * padded + (1.0 - SOURCE_WEIGHT) / size)


def _source_gaussians(source_model: HMM) -> tuple[np.ndarray, np.ndarray]:
    """The active source states' means (K, D) and covariances (K, D, D) in the data's units."""
    shift = np.asarray(source_model.shift, np.float64)
    scale = np.asarray(source_model.scale, np.float64)
    means_z, covs_z = state_gaussians(source_model)
    return means_z * scale + shift, covs_z * scale[None, :, None] * scale[None, None, :]


def traverse_source_states(
    source_model: HMM,
    target_demos,
    alpha: float = 0.3,
    log_prob_threshold: float | None = None,
    assign: str = "keyframe",
    covariance_floor: float = DEFAULT_COVARIANCE_FLOOR,
    coverage: float = DEFAULT_COVERAGE,
) -> TraversalResult:
    """The traversal step of ``state_traversal_transfer`` alone: its TraversalResult (states
    in the data's units, one event per keyframe), e.g. to count updates and new states.
    Arguments as in ``state_traversal_transfer``."""
    check_traversable(source_model)
    if not (0.0 < float(alpha) <= 1.0):
        raise ValueError(f"alpha must lie in (0, 1]; got {alpha!r}")
    target = as_demos(target_demos)
    check_feature_dim(source_model.num_features, target)
    means_x, covs_x = _source_gaussians(source_model)
    if log_prob_threshold is None:
        if not (0.0 < float(coverage) < 1.0):
            raise ValueError(f"coverage must lie in (0, 1) (the share of a state's mass inside the contour that explains a keyframe); got {coverage!r}")
        log_prob_threshold = default_log_prob_threshold(means_x, covs_x, float(coverage))
    return traverse_states(
        means_x, covs_x, target.to_sequences(), float(alpha), float(log_prob_threshold), assign, covariance_floor,
        covariance_type_of(source_model), np.asarray(source_model.scale, np.float64),
    )


def state_traversal_transfer(
    source_model: HMM,
    target_demos,
    alpha: float = 0.3,
    log_prob_threshold: float | None = None,
    key=None,
    max_iters: int | None = None,
    assign: str = "keyframe",
    covariance_floor: float = DEFAULT_COVARIANCE_FLOOR,
    transitions: str = "drop",
    coverage: float = DEFAULT_COVERAGE,
) -> HMM:
    """State Traversal Transfer (thesis Algorithm 1) of a Gaussian HMM to target demos.

    source_model: a Gaussian HMM (cj.fit with GaussianHMMConfig, or cj.gaussian_hmm) of any
        covariance type, which the traversal keeps (``traverse_states``), or a C-FlowHMM with
        base="gaussian_init" and base_components=1, whose affine layer's Gaussians are
        traversed (``cflow_jax.transfer.traversable``); inactive states are dropped.
    target_demos: Demos or a list of (T_i, D) arrays of the target skill.
    alpha: step size in (0, 1] of the mean and covariance updates.
    log_prob_threshold: a keyframe whose best state log-density (data units) is below it
        opens a new state. Default: ``default_log_prob_threshold`` of the source states (the
        log-density of the broadest source state on its ``coverage`` contour, 99.999 %). -inf:
        no new state; +inf: every keyframe opens one.
    coverage: in (0, 1), the contour of the default threshold; a larger coverage explains
        keyframes farther from the states, so fewer open new ones.
    key: an int seed or a PRNGKey of the Baum-Welch run; max_iters: its cap (default the source config's).
    assign: "keyframe" (default) or "demo", see ``traverse_states``.
    covariance_floor: in [0, 1], each traversed covariance stays >= this fraction of its
        reference (module docstring; 0 = the thesis' update).
    transitions: "drop" (default, the thesis: Baum-Welch starts from uniform initial,
        transition and end probabilities) or "mix" (starts from the source's mixed with
        uniform, ``SOURCE_WEIGHT``).
    Returns a model of the source's kind with K' >= K states (source states first, then the new ones) in
    the source's standardisation; its emissions are the traversed ones and its initial,
    transition and end probabilities are fitted on the target demos by EM with the
    emissions frozen. ``model.info`` is that EM's FitInfo.
    """
    if transitions not in TRANSITIONS:
        raise ValueError(f"transitions must be one of {TRANSITIONS}; got {transitions!r}")
    result = traverse_source_states(source_model, target_demos, alpha, log_prob_threshold, assign, covariance_floor, coverage)
    target = as_demos(target_demos)
    k_new = result.means.shape[0]

    # Back to the source's standardised units.
    shift = np.asarray(source_model.shift, np.float64)
    scale = np.asarray(source_model.scale, np.float64)
    new_means_z = (result.means - shift) / scale
    new_covs_z = result.covariances / scale[None, :, None] / scale[None, None, :]
    new_covs_z = 0.5 * (new_covs_z + np.swapaxes(new_covs_z, -1, -2))
    covariance_type = covariance_type_of(source_model)  # exactly of its type again after the change of units
    new_covs_z = np.stack([structured_covariance(c, covariance_type, np.ones(len(scale))) for c in new_covs_z])
    if covariance_type == "tied":
        new_covs_z = np.broadcast_to(new_covs_z[0], new_covs_z.shape)
    trils = _cholesky(new_covs_z)

    if transitions == "drop":
        log_initial = log_end = np.full(k_new, -np.log(k_new))
        log_trans = np.full((k_new, k_new), -np.log(k_new))
    else:
        active = np.asarray(source_model.state_mask)
        initial = np.asarray(source_model.initial_probs, np.float64)[active]
        transition = np.asarray(source_model.transition_matrix, np.float64)[np.ix_(active, active)]
        end = np.asarray(source_model.end_probs, np.float64)[active]
        trans_new = np.full((k_new, k_new), 1.0 / k_new)
        trans_new[: len(initial)] = np.exp(_mixed_log_probs(transition, k_new))
        log_initial, log_trans, log_end = _mixed_log_probs(initial, k_new), np.log(trans_new), _mixed_log_probs(end, k_new)

    dtype = source_model.shift.dtype
    config, emission = with_state_gaussians(source_model, new_means_z, trils)
    if max_iters is not None:
        config = config.replace(max_iters=check_int(max_iters, "max_iters", 1))
    model = HMM(
        config=config,
        log_initial=jnp.asarray(log_initial, dtype),
        log_transition=jnp.asarray(log_trans, dtype),
        log_end=jnp.asarray(log_end, dtype),
        emission=emission,
        shift=source_model.shift,
        scale=source_model.scale,
        state_mask=jnp.ones(k_new, bool),
    )
    key = as_key(key)
    if int(np.sum(np.asarray(target.lengths))) >= k_new:
        return em.fit(config, target, key, init_model=model, freeze=("emission",))
    # More states than target keyframes: fit's check guards emission estimation, which is
    # frozen here, so run the same EM directly.
    z = em._standardized(jnp.asarray(target.x, dtype), model.shift, model.scale, target.mask)
    return check_fit_trace(em.run_em_program(model, z, target.lengths, jax.random.split(key)[1], freeze=("emission",)))


def _cholesky(covs: np.ndarray) -> np.ndarray:
    """Lower Cholesky factors, with a growing diagonal jitter for numerically singular ones."""
    out = np.empty_like(covs)
    eye = np.eye(covs.shape[-1])
    for k, c in enumerate(covs):
        jitter = 0.0
        for _ in range(10):
            try:
                out[k] = np.linalg.cholesky(c + jitter * eye)
                break
            except np.linalg.LinAlgError:
                jitter = max(1e-10, 10 * jitter) * max(1.0, float(np.trace(c)) / len(c))
        else:
            raise ValueError(f"state {k}'s traversed covariance is not positive-definite")
    return out


def fine_tune(
    source_model: HMM,
    target_demos,
    key=None,
    freeze_transitions: bool = False,
    max_iters: int | None = None,
) -> HMM:
    """Fine-tune transfer: EM on the target demos starting from the source model's parameters.

    Works for every model kind (Gaussian, GenHMM, C-FlowHMM). The source's standardisation
    (shift, scale) and config are kept; the flow optimiser state starts afresh.
    key: an int seed or a PRNGKey of the EM run (default 0).
    freeze_transitions: keep the source's initial and transition probabilities fixed and
        adapt only the emissions and end probabilities.
    max_iters: cap on EM iterations (default the source config's).
    ``model.info.trace[0]`` is the source model's mean log-likelihood on the target demos.
    """
    if not isinstance(source_model, HMM):
        raise ValueError(f"source_model must be an HMM; got {type(source_model).__name__}")
    target = as_demos(target_demos)
    check_feature_dim(source_model.num_features, target)
    config = source_model.config
    if max_iters is not None:
        config = config.replace(max_iters=check_int(max_iters, "max_iters", 1))
    freeze = ("initial", "transition") if freeze_transitions else ()
    return em.fit(config, target, key, init_model=source_model, freeze=freeze)
