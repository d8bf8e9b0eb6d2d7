"""Inference on a (T, K) log-likelihood array and a length (layer 1).

``sequential``: forward (also fully in log space), backward, smoothed and pairwise posteriors,
Viterbi and posterior sampling as scans over time; ``parallel``: the forward filter, smoother
and Viterbi as associative scans. ``cflow_jax.inference.forward`` and the other names of
``sequential`` load from it on first use.
"""

from typing import TYPE_CHECKING

from cflow_jax._utils.lazy import module_names

__getattr__, __dir__ = module_names(__name__, "sequential")

if TYPE_CHECKING:  # for static analysis and editors; at run time the names load on first use
    from cflow_jax.inference.sequential import *  # noqa: F403
