"""Monitors (layer 4): is an execution a success or a near-miss, and when does it leave the success path?

``fit`` is ``cj.fit_monitor`` (one model or a sweep); ``one_model`` fits the monitor of one
model, ``kfree`` the K-free monitor of a sweep; the features are in ``features`` (a recurrence
over keyframes in ``steps``, the goal Gaussian in ``goal``), the rules in ``classifier``,
``feature_choice``, ``crossfit`` and ``alarm``, the fitted object in ``fitted``; ``online`` and
``stream`` monitor while an execution runs; ``checkpoint`` saves monitors; ``defaults`` names
the default feature sets. ``cflow_jax.monitor`` has the names of ``fit``
(``cj.monitor.FEATURE_SETS``, ``fit_monitor_from_features``, ...), loaded on first use, so that
importing one module of the package loads no other.
"""

from typing import TYPE_CHECKING

from cflow_jax._utils.lazy import module_names

__getattr__, __dir__ = module_names(__name__, "fit")

if TYPE_CHECKING:  # for static analysis and editors; at run time the names load on first use
    from cflow_jax.monitor.fit import *  # noqa: F403
