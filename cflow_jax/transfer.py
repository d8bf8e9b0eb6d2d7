"""Transfer of a goal model from a source skill to a target skill with few demonstrations.

``state_traversal_transfer`` (thesis Algorithm 1, Gaussian HMMs): walk the target
keyframes through the source model's states, moving the state that explains a keyframe
toward it or adding a new state where none does, then fix the emissions and learn the
initial, transition and end probabilities by Baum-Welch.

``fine_tune`` (any model kind, C-FlowHMM in particular): continue EM on the target demos
from the source model's parameters, keeping the source's standardisation.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cflow_jax import em
from cflow_jax._validation import as_demos, as_key, check_feature_dim, check_fit_trace, check_int
from cflow_jax.data.demos import Demos
from cflow_jax.emissions.gaussian import GaussianHMMConfig, GaussianParams
from cflow_jax.hmm import HMM

__all__ = [
    "DEFAULT_COVERAGE",
    "TraversalResult",
    "default_log_prob_threshold",
    "fine_tune",
    "state_traversal_transfer",
    "traverse_states",
]

DEFAULT_COVERAGE = 0.99
"""Coverage of the default State Traversal threshold (see ``default_log_prob_threshold``)."""

SOURCE_WEIGHT = 0.5
"""Starting probabilities of the transferred model's Baum-Welch: this share from the source
model (zero on the new states) and the rest uniform over all states, so that every
probability starts positive (EM never revives a zero) and the source's structure is kept."""


def _gaussian_log_pdf(x: np.ndarray, means: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """log N(x; mu_k, Z_k) for all k. (D,), (K, D), (K, D, D) -> (K,), float64."""
    d = x.shape[0]
    diff = x[None, :] - means
    sol = np.linalg.solve(covs, diff[:, :, None])[:, :, 0]
    _, logdet = np.linalg.slogdet(covs)
    return -0.5 * (np.sum(diff * sol, axis=1) + logdet + d * np.log(2 * np.pi))


def default_log_prob_threshold(means, covariances, coverage: float = DEFAULT_COVERAGE) -> float:
    """The default State Traversal threshold, in the data's units.

    A keyframe counts as explained by a state when its log-density there is at least what
    the broadest state (largest covariance determinant) gives on its own ``coverage``
    contour: min_k log N at Mahalanobis radius^2 = chi2.ppf(coverage, D), i.e.
    min_k [-chi2.ppf(coverage, D) / 2 - log det(2 pi Z_k) / 2]. For 0.99 a keyframe inside
    the 99 % ellipsoid of any state is explained by it; one far from every state is not.
    means: (K, D), covariances: (K, D, D).
    """
    means = np.asarray(means, np.float64)
    covs = np.asarray(covariances, np.float64)
    d = means.shape[1]
    from scipy.stats import chi2  # scipy.stats costs ~0.5 s to import: only when needed

    r2 = chi2.ppf(coverage, d)
    _, logdet = np.linalg.slogdet(covs)
    return float(np.min(-0.5 * r2 - 0.5 * (logdet + d * np.log(2 * np.pi))))


class TraversalResult(NamedTuple):
    """Outcome of the traversal (data units, float64).

    means: (K', D); covariances: (K', D, D); the first K rows are the source states.
    events: one (demo index, keyframe index, state, "update" | "new") per keyframe.
    num_source_states: K.
    """

    means: np.ndarray
    covariances: np.ndarray
    events: list
    num_source_states: int


def traverse_states(means, covariances, sequences, alpha: float, log_prob_threshold: float, assign: str = "keyframe") -> TraversalResult:
    """The emission part of Algorithm 1, in numpy (sequential, with a growing state set).

    For each keyframe kf of each sequence, in order, with the best state b = argmax_k log N(kf; mu_k, Z_k):
    if log N(kf; mu_b, Z_b) >= log_prob_threshold (update)
        mu_b <- mu_b + alpha (kf - mu_b);  Z_b <- Z_b + alpha ((mu_b - kf)(mu_b - kf)^T - Z_b)
        (the covariance uses the updated mean, as the thesis writes)
    else (new state)
        mu = kf, Z = the mean of the covariances of the states at that moment.
    assign="keyframe": log-probs are computed against the current states before each
    keyframe. assign="demo": the thesis' literal order, log-probs of a whole demo computed
    once against the states as they stand at its start (states added during the demo are
    not candidates for its later keyframes; the one a keyframe picks is updated in place).
    """
    if assign not in ("keyframe", "demo"):
        raise ValueError(f"assign must be 'keyframe' or 'demo'; got {assign!r}")
    mus = [np.array(m, np.float64) for m in np.asarray(means, np.float64)]
    zs = [np.array(z, np.float64) for z in np.asarray(covariances, np.float64)]
    num_source = len(mus)
    events = []
    for r, seq in enumerate(sequences):
        seq = np.asarray(seq, np.float64)
        if assign == "demo":
            table = np.stack([_gaussian_log_pdf(kf, np.stack(mus), np.stack(zs)) for kf in seq])
        for t, kf in enumerate(seq):
            log_probs = table[t] if assign == "demo" else _gaussian_log_pdf(kf, np.stack(mus), np.stack(zs))
            best = int(np.argmax(log_probs))
            if log_probs[best] >= log_prob_threshold:
                mus[best] = mus[best] + alpha * (kf - mus[best])
                diff = (mus[best] - kf)[:, None]
                zs[best] = zs[best] + alpha * (diff @ diff.T - zs[best])
                events.append((r, t, best, "update"))
            else:
                new_cov = np.mean(np.stack(zs), axis=0)
                mus.append(kf.copy())
                zs.append(new_cov)
                events.append((r, t, len(mus) - 1, "new"))
    return TraversalResult(np.stack(mus), np.stack(zs), events, num_source)


def _mixed_log_probs(source_probs: np.ndarray, size: int) -> np.ndarray:
    """log of SOURCE_WEIGHT * (source, zero-padded to size) + (1 - SOURCE_WEIGHT) * uniform, last axis."""
    pad = [(0, 0)] * (source_probs.ndim - 1) + [(0, size - source_probs.shape[-1])]
    padded = np.pad(source_probs, pad)
    padded = padded / padded.sum(axis=-1, keepdims=True)
    return np.log(SOURCE_WEIGHT * padded + (1.0 - SOURCE_WEIGHT) / size)


def _check_source_gaussian(source_model) -> None:
    if not isinstance(source_model, HMM):
        raise ValueError(f"source_model must be an HMM; got {type(source_model).__name__}")
    if not isinstance(source_model.config, GaussianHMMConfig) or not isinstance(source_model.emission, GaussianParams):
        raise ValueError(
            "state_traversal_transfer needs a Gaussian HMM source (its states are Gaussians to move); "
            f"got a {type(source_model.config).__name__} model: use cj.fine_tune for other kinds"
        )


def state_traversal_transfer(
    source_model: HMM,
    target_demos,
    alpha: float = 0.3,
    log_prob_threshold: float | None = None,
    key=None,
    max_iters: int | None = None,
    assign: str = "keyframe",
) -> HMM:
    """State Traversal Transfer (thesis Algorithm 1) of a Gaussian HMM to target demos.

    source_model: a Gaussian HMM (cj.fit with GaussianHMMConfig, or cj.gaussian_hmm);
        inactive (masked) states are dropped.
    target_demos: Demos or a list of (T_i, D) arrays of the target skill.
    alpha: step size in (0, 1] of the mean and covariance updates.
    log_prob_threshold: a keyframe whose best state log-density (data units) is below it
        opens a new state. Default: ``default_log_prob_threshold`` of the source states
        (the log-density of the broadest source state on its 99 % contour).
    key: an int seed or a PRNGKey of the Baum-Welch run; max_iters: its cap (default the source config's).
    assign: "keyframe" (default) or "demo", see ``traverse_states``.
    Returns a Gaussian HMM with K' >= K states (source states first, then the new ones) in
    the source's standardisation; its emissions are the traversed ones and its initial,
    transition and end probabilities are fitted on the target demos by EM with the
    emissions frozen, starting from the source's probabilities mixed with uniform
    (``SOURCE_WEIGHT``). ``model.info`` is that EM's FitInfo.
    """
    _check_source_gaussian(source_model)
    if not (0.0 < float(alpha) <= 1.0):
        raise ValueError(f"alpha must lie in (0, 1]; got {alpha!r}")
    target = as_demos(target_demos)
    check_feature_dim(source_model.num_features, target)

    active = np.asarray(source_model.state_mask)
    shift = np.asarray(source_model.shift, np.float64)
    scale = np.asarray(source_model.scale, np.float64)
    means_z = np.asarray(source_model.emission.means, np.float64)[active]
    covs_z = np.asarray(source_model.emission.covariances, np.float64)[active]
    means_x = means_z * scale + shift
    covs_x = covs_z * scale[None, :, None] * scale[None, None, :]
    if log_prob_threshold is None:
        log_prob_threshold = default_log_prob_threshold(means_x, covs_x)
    log_prob_threshold = float(log_prob_threshold)

    result = traverse_states(means_x, covs_x, target.to_sequences(), float(alpha), log_prob_threshold, assign)
    k_new = result.means.shape[0]

    # Back to the source's standardised units.
    new_means_z = (result.means - shift) / scale
    new_covs_z = result.covariances / scale[None, :, None] / scale[None, None, :]
    new_covs_z = 0.5 * (new_covs_z + np.swapaxes(new_covs_z, -1, -2))
    trils = _cholesky(new_covs_z)

    initial = np.asarray(source_model.initial_probs, np.float64)[active]
    transition = np.asarray(source_model.transition_matrix, np.float64)[np.ix_(active, active)]
    end = np.asarray(source_model.end_probs, np.float64)[active]
    trans_new = np.full((k_new, k_new), 1.0 / k_new)
    trans_new[: len(initial)] = np.exp(_mixed_log_probs(transition, k_new))

    dtype = source_model.shift.dtype
    config = source_model.config.replace(num_states=k_new)
    if max_iters is not None:
        config = config.replace(max_iters=check_int(max_iters, "max_iters", 1))
    model = HMM(
        config=config,
        log_initial=jnp.asarray(_mixed_log_probs(initial, k_new), dtype),
        log_transition=jnp.asarray(np.log(trans_new), dtype),
        log_end=jnp.asarray(_mixed_log_probs(end, k_new), dtype),
        emission=GaussianParams(jnp.asarray(new_means_z, dtype), jnp.asarray(trils, dtype)),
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
    return check_fit_trace(em._run_em_jit(model, z, target.lengths, jax.random.split(key)[1], freeze=("emission",)))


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
