"""Transfer of a goal model from a source skill to a target skill with few demonstrations (layer 4).

``target_model``: State Traversal Transfer and fine-tuning; ``traversal``: the traversal in
numpy; ``traversable``: the per-state Gaussians a source model offers. ``cflow_jax.transfer``
has the names of ``target_model``, loaded on first use.
"""

from typing import TYPE_CHECKING

from cflow_jax._utils.lazy import module_names

__getattr__, __dir__ = module_names(__name__, "target_model")

if TYPE_CHECKING:  # for static analysis and editors; at run time the names load on first use
    from cflow_jax.transfer.target_model import *  # noqa: F403
