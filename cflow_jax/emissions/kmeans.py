"""Weighted k-means with k-means++ seeding: the one k-means of the package.

Used for the "kmeans" start of every model kind (hard state responsibilities of the valid
keyframes, ``em.kmeans_responsibilities``) and for the centres of the C-FlowHMM's mixture
base (``mixture_base.init_mixture``). Pure and jittable; the number of clusters is static.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

Array = jax.Array


def weighted_kmeans(
    key, points: Array, weights: Array, num_clusters: int, cluster_mask: Array | None = None, iters: int = 20, fallback: Array | None = None
) -> tuple[Array, Array]:
    """Hard k-means on points (N, D) with weights (N,) >= 0 (0 leaves a point out).

    Seeding (k-means++): centre i is a point drawn with probability proportional to
    weight * squared distance to the nearest earlier centre (the first one: to weight).
    cluster_mask: optional (M,) bool, only these clusters take points (the others keep
        their seed and are never assigned).
    fallback: optional (M, D) centres used where no point can be drawn (no weight, or every
        weighted point already a centre), so the centres are always finite.
    Returns (centres (M, D), assignment one-hot (N, M) of the nearest allowed centre).
    """
    m = num_clusters
    inactive = jnp.zeros((1, m), points.dtype) if cluster_mask is None else jnp.where(cluster_mask, 0.0, jnp.inf)[None].astype(points.dtype)
    keys = jax.random.split(key, m)
    has_weight = jnp.sum(weights) > 1e-8

    def squared_distances(centers):
        return jnp.sum((points[:, None] - centers[None]) ** 2, -1)  # (N, M)

    def add_center(centers, i):
        d2 = jnp.min(squared_distances(centers) + jnp.where(jnp.arange(m) < i, 0.0, jnp.inf)[None], axis=1)
        d2 = jnp.where(jnp.isfinite(d2), d2, 1.0)  # the first centre: the weights alone
        score = weights * d2
        logits = jnp.where(weights > 0, jnp.log(score + 1e-12), -jnp.inf)
        choice = jax.random.categorical(keys[i], logits)
        if fallback is None:
            return centers.at[i].set(points[choice]), None
        drawable = has_weight & (jnp.sum(score) > 1e-12)
        return centers.at[i].set(jnp.where(drawable, points[choice], fallback[i])), None

    start = jnp.zeros((m, points.shape[1]), points.dtype) if fallback is None else fallback
    centers, _ = lax.scan(add_center, start, jnp.arange(m))

    def assign(centers):
        return jax.nn.one_hot(jnp.argmin(squared_distances(centers) + inactive, axis=1), m, dtype=points.dtype)

    def lloyd(centers, _):
        w = assign(centers) * weights[:, None]
        counts = w.sum(0)
        new = (w.T @ points) / jnp.maximum(counts, 1e-12)[:, None]
        return jnp.where(counts[:, None] > 1e-8, new, centers), None

    centers, _ = lax.scan(lloyd, centers, None, length=iters)
    return centers, assign(centers)
