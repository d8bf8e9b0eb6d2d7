"""State Traversal (thesis Algorithm 1, the emission part) in numpy, in the data's units.

A sequential walk over target keyframes with a growing list of Gaussian states: the state
that explains a keyframe (log-density >= a threshold) moves toward it, otherwise the
keyframe opens a new state. ``cflow_jax.transfer.state_traversal_transfer`` builds the
transferred HMM from the result; its docstring gives the floor and the threshold.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["DEFAULT_COVARIANCE_FLOOR", "DEFAULT_COVERAGE", "TraversalResult", "default_log_prob_threshold", "structured_covariance", "traverse_states"]

DEFAULT_COVERAGE = 0.99999
"""Coverage of the default State Traversal threshold (see ``default_log_prob_threshold``):
a keyframe within the 99.999 % contour of the broadest source state (Mahalanobis radius 5.3
in D = 4) is explained by a state; chosen with DEFAULT_COVARIANCE_FLOOR on the tuning pairs."""

DEFAULT_COVARIANCE_FLOOR = 0.75
"""Default floor of a traversed covariance relative to its reference
(``cflow_jax.transfer``'s docstring), used by ``state_traversal_transfer``; chosen on the
tuning pairs of ``cflow_jax.experiments.transfer`` (TUNE_PAIRS)."""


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
    The default coverage is DEFAULT_COVERAGE.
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


def _floored(cov: np.ndarray, ref_chol: np.ndarray, floor: float) -> np.ndarray:
    """cov with the eigenvalues of L^-1 cov L^-T raised to at least floor (L: ref_chol). (D, D)."""
    w = np.linalg.solve(ref_chol, np.linalg.solve(ref_chol, cov).T).T
    vals, vecs = np.linalg.eigh(0.5 * (w + w.T))
    if vals.min() >= floor:
        return cov
    w = (vecs * np.maximum(vals, floor)) @ vecs.T
    out = ref_chol @ w @ ref_chol.T
    return 0.5 * (out + out.T)


def structured_covariance(cov: np.ndarray, covariance_type: str, scale: np.ndarray) -> np.ndarray:
    """The covariance of ``covariance_type`` nearest to cov (D, D), data units, the type
    holding in the units x / scale (scale (D,)): "diag" keeps the diagonal, "spherical"
    the mean of the standardised variances, "full" and "tied" all of it. (D, D)."""
    if covariance_type == "diag":
        return np.diag(np.diag(cov))
    if covariance_type == "spherical":
        return np.mean(np.diag(cov) / scale**2) * np.diag(scale**2)
    return cov


def traverse_states(
    means,
    covariances,
    sequences,
    alpha: float,
    log_prob_threshold: float,
    assign: str = "keyframe",
    covariance_floor: float = 0.0,
    covariance_type: str = "full",
    scale=None,
) -> TraversalResult:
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
    covariance_floor: after an update, Z_b is kept >= covariance_floor x its reference
    (source covariance, or the one it opened with) in the Loewner order; 0 (default here) is
    the thesis' update.
    covariance_type: the source's (``GaussianHMMConfig``); an update keeps it: after the
    update "diag" and "spherical" keep the nearest covariance of their type
    (``structured_covariance``, in the units x / scale, scale (D,) default ones), and
    "tied" gives the updated covariance to every state (one shared covariance that every
    keyframe moves; its floor's reference is the source's). The floor keeps each type.
    """
    from cflow_jax.emissions.gaussian import check_covariance_type

    check_covariance_type(covariance_type)
    if assign not in ("keyframe", "demo"):
        raise ValueError(f"assign must be 'keyframe' or 'demo'; got {assign!r}")
    floor = float(covariance_floor)
    if not (0.0 <= floor <= 1.0):
        raise ValueError(f"covariance_floor must lie in [0, 1] (a fraction of each state's reference covariance); got {covariance_floor!r}")
    mus = [np.array(m, np.float64) for m in np.asarray(means, np.float64)]
    zs = [np.array(z, np.float64) for z in np.asarray(covariances, np.float64)]
    scale = np.ones(len(mus[0])) if scale is None else np.asarray(scale, np.float64)
    refs = [np.linalg.cholesky(z) for z in zs] if floor > 0 else None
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
                zs[best] = structured_covariance(zs[best] + alpha * (diff @ diff.T - zs[best]), covariance_type, scale)
                if refs is not None:
                    zs[best] = structured_covariance(_floored(zs[best], refs[best], floor), covariance_type, scale)
                if covariance_type == "tied":
                    zs = [zs[best].copy() for _ in zs]
                events.append((r, t, best, "update"))
            else:
                new_cov = zs[0].copy() if covariance_type == "tied" else np.mean(np.stack(zs), axis=0)
                mus.append(kf.copy())
                zs.append(new_cov)
                if refs is not None:
                    refs.append(refs[0] if covariance_type == "tied" else np.linalg.cholesky(new_cov))
                events.append((r, t, len(mus) - 1, "new"))
    return TraversalResult(np.stack(mus), np.stack(zs), events, num_source)
