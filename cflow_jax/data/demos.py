"""The ``Demos`` container: a padded batch of variable-length keyframe sequences.

Besides the keyframes, a Demos may carry the demonstration id of every sequence (``ids``):
several keyframe sequences drawn from one recorded demonstration share an id, and whatever
holds out demonstrations (a flow's capacity search, a monitor's cross-fitting, a split by
demonstration) keeps them together. The ids live on the host: they are not a pytree leaf, so
jit, vmap and compiled-program caching see only ``x`` and ``lengths`` (a Demos rebuilt from
its leaves, e.g. inside jit or by ``jax.tree_util.tree_map``, has ``ids=None``).
"""

from __future__ import annotations

import dataclasses
import weakref
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from cflow_jax._utils.host_arrays import take, to_device
from cflow_jax.data.checks import check_sequences, is_integer
from cflow_jax.data.demo_files import per_sequence

Array = jax.Array


def length_mask(lengths, num_steps: int):
    """(R, num_steps) bool, True on the first lengths[r] steps of row r. (R,) int -> (R, num_steps).

    numpy lengths give a numpy mask (no jax op, e.g. before a fit's one program); jax or
    traced lengths give a jax one."""
    xp = np if isinstance(lengths, np.ndarray) else jnp
    return xp.arange(num_steps)[None, :] < lengths[:, None]


# jax arrays are immutable: one whose values were all checked finite (built by from_sequences,
# or checked by as_demos) is not checked again. The check reads every value on the host, a few
# milliseconds per scoring call on 3.2M values, as long as the forward pass itself takes.
_CHECKED_FINITE = weakref.WeakValueDictionary()


def _remember_finite(x) -> None:
    if isinstance(x, jax.Array):
        _CHECKED_FINITE[id(x)] = x


def _known_finite(x) -> bool:
    return isinstance(x, jax.Array) and _CHECKED_FINITE.get(id(x)) is x


def default_float_dtype():
    """float32, or float64 when ``jax_enable_x64`` is on."""
    return jnp.zeros(()).dtype


def check_ids(ids, num_sequences: int, name: str = "ids") -> np.ndarray | None:
    """ids as an (R,) numpy array of numbers or strings, or None; a ValueError says what to pass."""
    return per_sequence(ids, num_sequences, name, entry="demonstration id")


@dataclasses.dataclass(frozen=True)
class Demos:
    """A batch of R demonstrations padded to T_max keyframes.

    x: (R, T_max, D) float; rows past a sequence's length are zero.
    lengths: (R,) int32, each in 1..T_max.
    ids: (R,) numpy array (numbers or strings), the demonstration each sequence comes from
        (sequences drawn from one demonstration share it), or None: every sequence its own
        demonstration. Set by every file loader and by ``cj.datasets.lasa_keyframes``; kept
        by indexing, ``reversed`` and ``concatenate``; not a pytree leaf (module docstring).
    """

    x: Array
    lengths: Array
    ids: np.ndarray | None = None

    def __post_init__(self):
        if self.ids is not None:
            object.__setattr__(self, "ids", check_ids(self.ids, int(np.shape(self.x)[0])))

    def replace(self, **changes) -> "Demos":
        """A copy with the given fields replaced (``ids`` are kept unless replaced)."""
        return dataclasses.replace(self, **changes)

    def with_ids(self, ids) -> "Demos":
        """The same sequences with demonstration ids (R,) (or None to drop them)."""
        return self.replace(ids=ids)

    @classmethod
    def from_sequences(cls, sequences: Sequence, dtype=None, ids=None) -> "Demos":
        """Pads a list of (T_i, D) array-likes (or takes one (T, D) array as one sequence).

        ids: optional (R,) demonstration id of every sequence. Raises ValueError on bad input."""
        arrays = check_sequences(sequences)
        dtype = dtype or default_float_dtype()
        lengths = np.array([a.shape[0] for a in arrays], dtype=np.int32)
        num_features = arrays[0].shape[1]
        x = np.zeros((len(arrays), int(lengths.max()), num_features), dtype=np.float64)
        for r, a in enumerate(arrays):
            x[r, : a.shape[0]] = a
        demos = cls(x=to_device(x, dtype), lengths=to_device(lengths), ids=ids)
        _remember_finite(demos.x)  # check_sequences checked every value
        return demos

    @classmethod
    def from_padded(cls, x, lengths, ids=None) -> "Demos":
        """From an already padded (R, T_max, D) array and (R,) lengths; values past a length are ignored."""
        x = np.asarray(x)
        lengths = np.asarray(lengths)
        if x.ndim != 3:
            raise ValueError(f"padded demos must have shape (R, T_max, D); got shape {x.shape}")
        if lengths.shape != (x.shape[0],):
            raise ValueError(f"lengths must have shape ({x.shape[0]},); got {lengths.shape}")
        return cls.from_sequences([x[r, : int(n)] for r, n in enumerate(lengths)], ids=ids)

    @classmethod
    def from_concatenated(cls, x, lengths, dtype=None, ids=None) -> "Demos":
        """hmmlearn's layout: all keyframes stacked in x (N, D), split by lengths (R,) summing to N;
        ids: optional (R,) demonstration id of every sequence."""
        x = np.asarray(x)
        if x.ndim != 2:
            hint = " (for a single feature use x[:, None])" if x.ndim == 1 else ""
            raise ValueError(f"x must have shape (N, D), the sequences stacked; got shape {x.shape}{hint}")
        if is_integer(lengths):
            lengths = [lengths]
        lengths = np.asarray(lengths)
        if lengths.ndim != 1 or lengths.size == 0:
            raise ValueError(f"lengths must be a non-empty 1-D list of sequence lengths; got shape {lengths.shape}")
        if lengths.dtype.kind not in "iu":
            if lengths.dtype.kind == "f" and np.all(lengths == np.round(lengths)):
                lengths = lengths.astype(np.int64)
            else:
                raise ValueError(f"lengths must be integers; got {lengths.tolist()}")
        if np.any(lengths < 1):
            bad = int(np.flatnonzero(lengths < 1)[0])
            raise ValueError(f"lengths must be >= 1; sequence {bad} has length {int(lengths[bad])}")
        if int(lengths.sum()) != x.shape[0]:
            raise ValueError(
                f"lengths sum to {int(lengths.sum())} but x has {x.shape[0]} rows: they must be equal "
                "(x stacks every sequence's keyframes, lengths gives each sequence's count)"
            )
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        return cls.from_sequences([x[s : s + n] for s, n in zip(starts, lengths)], dtype=dtype, ids=ids)

    @property
    def num_demonstrations(self) -> int:
        """The number of distinct demonstration ids (R when the Demos carry none)."""
        return len(self) if self.ids is None else int(np.unique(self.ids).size)

    @property
    def num_features(self) -> int:
        return int(self.x.shape[-1])

    @property
    def max_length(self) -> int:
        return int(self.x.shape[1])

    @property
    def mask(self) -> Array:
        """(R, T_max) bool: True on real keyframes."""
        return length_mask(self.lengths, self.x.shape[1])

    def __len__(self) -> int:
        return int(self.x.shape[0])

    def __getitem__(self, index) -> "Demos":
        """Subset by an int, slice, index array or boolean mask (padding and ids are kept)."""
        if isinstance(index, (int, np.integer)):
            index = [int(index)]
        index = np.asarray(np.arange(len(self))[index]).reshape(-1)
        if index.size == 0:
            raise ValueError("the index selects no demonstration")
        return Demos(x=take(self.x, index), lengths=take(self.lengths, index), ids=None if self.ids is None else self.ids[index])

    def reversed(self) -> "Demos":
        """Each sequence time-reversed within its own length (the 'reversed negatives'); ids kept."""
        t = jnp.arange(self.x.shape[1])[None, :]
        source = jnp.where(t < self.lengths[:, None], self.lengths[:, None] - 1 - t, t)
        x = jnp.take_along_axis(self.x, source[:, :, None], axis=1)
        return self.replace(x=jnp.where(self.mask[:, :, None], x, 0.0))

    def to_sequences(self) -> list[np.ndarray]:
        """The unpadded sequences as a list of (T_i, D) numpy arrays."""
        x = np.asarray(self.x)
        return [x[r, :n] for r, n in enumerate(np.asarray(self.lengths))]

    def concatenate(self, other: "Demos") -> "Demos":
        """Both batches in one, padded to the longer T_max.

        ids are concatenated as they are: a sequence of ``other`` whose id equals one of
        ``self``'s counts as the same demonstration (as a near-miss drawn from it does); give
        distinct ids (``with_ids``) to batches of different demonstrations. Either both
        batches carry ids or neither does."""
        if (self.ids is None) != (other.ids is None):
            raise ValueError(
                "one batch carries demonstration ids and the other does not: give both ids "
                "(demos.with_ids(ids)) or drop them (demos.with_ids(None))"
            )
        ids = None if self.ids is None else np.concatenate([self.ids, other.ids])
        return Demos.from_sequences(self.to_sequences() + other.to_sequences(), dtype=self.x.dtype, ids=ids)

    def __repr__(self) -> str:
        demonstrations = "" if self.ids is None else f", demonstrations={self.num_demonstrations}"
        return f"Demos(R={len(self)}, T_max={self.max_length}, D={self.num_features}{demonstrations})"


# x and lengths are the leaves; ids stay on the host (a Demos rebuilt from leaves has none).
jax.tree_util.register_pytree_with_keys(
    Demos,
    lambda d: (((jax.tree_util.GetAttrKey("x"), d.x), (jax.tree_util.GetAttrKey("lengths"), d.lengths)), None),
    lambda _, leaves: Demos(*leaves),
    lambda d: ((d.x, d.lengths), None),
)


def as_demos(demos):
    """Demos from Demos, a list of (T_i, D) arrays or one (T, D) array; checks values are finite."""
    if isinstance(demos, Demos):
        shape = tuple(np.shape(demos.x))
        lengths = np.asarray(demos.lengths)
        if len(shape) != 3 or lengths.shape != shape[:1]:
            raise ValueError(f"Demos must hold x of shape (R, T_max, D) and lengths (R,); got {shape}, {lengths.shape}")
        if shape[0] == 0:
            raise ValueError("Demos is empty: at least one sequence is needed")
        if np.any(lengths < 1) or np.any(lengths > shape[1]):
            raise ValueError(f"Demos lengths must lie in 1..{shape[1]}; got {lengths.min()}..{lengths.max()}")
        if _known_finite(demos.x):
            return demos
        x = np.asarray(demos.x)
        # A finite sum proves every value finite; only then is the slower masked check skipped
        # (and x remembered: NaN in its padding would be real values under other lengths).
        if np.isfinite(x.sum(dtype=np.float64)):
            _remember_finite(demos.x)
        elif not np.all(np.isfinite(x[length_mask(lengths, x.shape[1])])):
            raise ValueError("Demos contain NaN or inf values: remove or impute them")
        return demos
    return Demos.from_sequences(demos)
