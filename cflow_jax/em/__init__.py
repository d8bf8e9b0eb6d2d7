"""Expectation-maximisation for every model kind (layer 3); it knows no storage and no capacity search.

``steps``: one E-step and closed-form M-step; ``start``: the standardisation and the starting
model; ``loop``: the EM loop (``EMState``, ``em_continue``) and ``em.fit``, EM alone.
``cflow_jax.em`` has the names of ``loop`` (``em.fit``, ``em.em_continue``, ...), loaded on
first use.
"""

from typing import TYPE_CHECKING

from cflow_jax._utils.lazy import module_names

__getattr__, __dir__ = module_names(__name__, "loop")

if TYPE_CHECKING:  # for static analysis and editors; at run time the names load on first use
    from cflow_jax.em.loop import *  # noqa: F403
