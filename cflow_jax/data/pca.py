"""Skill-specific PCA of keyframe features, fitted on the valid keyframes of training demos.

Padding rows (past each sequence's length) never enter the fit, and stay zero after
``transform`` / ``inverse_transform``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from cflow_jax.data.demos import as_demos
from cflow_jax.data.demos import Demos, default_float_dtype

__all__ = ["PCA"]

Array = jax.Array


@struct.dataclass
class PCA:
    """A fitted linear projection z = (x - mean) @ components.T.

    mean: (D,) mean of the training keyframes.
    components: (C, D) orthonormal rows, by decreasing explained variance; the sign of each
        row is fixed so that its largest-magnitude entry is positive (deterministic fits).
    explained_variance: (C,) variance of the training keyframes along each component
        (divided by N - 1, N the number of training keyframes; by 1 when N = 1).
    """

    mean: Array
    components: Array
    explained_variance: Array

    @property
    def num_components(self) -> int:
        return int(self.components.shape[0])

    @property
    def num_features(self) -> int:
        return int(self.components.shape[1])

    @classmethod
    def fit(cls, demos: Demos, num_components: int | None = None, variance: float | None = None) -> "PCA":
        """Fits on the N valid keyframes of ``demos`` (R, T_max, D).

        num_components: C, in 1..min(D, N). variance: alternatively a fraction in (0, 1]; C is
        then the smallest count whose components explain at least that fraction of the
        total variance. With neither, C = min(D, N). Raises ValueError on bad arguments.
        """
        demos = as_demos(demos)
        if num_components is not None and variance is not None:
            raise ValueError("give either num_components or variance, not both")
        x = np.asarray(demos.x, dtype=np.float64)
        valid = np.asarray(demos.mask)
        points = x[valid]  # (N, D)
        num_points, num_features = points.shape
        if num_components is not None:
            if not isinstance(num_components, (int, np.integer)) or num_components < 1:
                raise ValueError(f"num_components must be an integer >= 1; got {num_components!r}")
            if num_components > num_features:
                raise ValueError(f"num_components={num_components} exceeds the feature dimension D={num_features}")
            if num_components > num_points:
                raise ValueError(
                    f"num_components={num_components} exceeds the {num_points} training keyframes: "
                    "use fewer components or more demonstrations"
                )
        if variance is not None and not (0.0 < float(variance) <= 1.0):
            raise ValueError(f"variance must be a fraction in (0, 1]; got {variance!r}")

        mean = points.mean(axis=0)
        _, singular, vt = np.linalg.svd(points - mean, full_matrices=False)  # vt: (min(N, D), D)
        explained = singular**2 / max(num_points - 1, 1)
        biggest = np.argmax(np.abs(vt), axis=1)
        vt = vt * np.sign(vt[np.arange(vt.shape[0]), biggest])[:, None]

        if num_components is None:
            num_components = vt.shape[0]
            if variance is not None:
                total = explained.sum()
                if total <= 0:
                    num_components = 1
                else:
                    ratio = np.cumsum(explained) / total
                    num_components = int(np.searchsorted(ratio, float(variance) - 1e-12) + 1)
                    num_components = min(num_components, vt.shape[0])
        dtype = default_float_dtype()
        return cls(
            mean=jnp.asarray(mean, dtype=dtype),
            components=jnp.asarray(vt[:num_components], dtype=dtype),
            explained_variance=jnp.asarray(explained[:num_components], dtype=dtype),
        )

    def _check(self, demos: Demos, expected: int, space: str) -> Demos:
        demos = as_demos(demos)
        if demos.num_features != expected:
            raise ValueError(
                f"the demos have {demos.num_features} features but this PCA expects {expected} in its {space} space"
            )
        return demos

    def transform(self, demos: Demos) -> Demos:
        """(R, T_max, D) keyframes -> (R, T_max, C) component scores; padding stays zero, ids are kept."""
        demos = self._check(demos, self.num_features, "input")
        z = (demos.x - self.mean) @ self.components.T
        return demos.replace(x=jnp.where(demos.mask[:, :, None], z, 0.0).astype(demos.x.dtype))

    def inverse_transform(self, demos: Demos) -> Demos:
        """(R, T_max, C) component scores -> (R, T_max, D) keyframes; padding stays zero, ids are kept."""
        demos = self._check(demos, self.num_components, "component")
        x = demos.x @ self.components + self.mean
        return demos.replace(x=jnp.where(demos.mask[:, :, None], x, 0.0).astype(demos.x.dtype))
