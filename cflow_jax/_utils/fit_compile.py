"""How the programs of one fit are compiled.

``cj.fit``'s program (``em.start_and_run_em``; ``run_em`` from an init_model; the starting
model of a checkpointed fit) is compiled for one data shape and config and run once: each fold
of a cross-fitted monitor, each transfer, each new data set has shapes of its own, so on CPU
its compilation is most of the wait. XLA's legacy CPU emitters compile it about a third faster
than the newer fusion emitters, at a run-time cost (measured: README, Start-up). The capacity
search's member program (one per config, run for a few folds and levels) takes them too
(docs/flow_cost.md: the C-FlowHMM's fit 46 -> 38 s cold). Programs run many times keep XLA's
defaults: scoring (bucketed, reused), checkpointed EM chunks and sweeps.
``CFLOW_JAX_FAST_COMPILE=off`` (read at import) compiles fit programs with the defaults too.
"""

from __future__ import annotations

import os
import threading

import jax

FIT_COMPILER_OPTIONS = {} if os.environ.get("CFLOW_JAX_FAST_COMPILE", "").lower() == "off" else {"xla_cpu_use_fusion_emitters": False}


class fit_jit:
    """``jax.jit(fun, **jit_kwargs)``, with ``FIT_COMPILER_OPTIONS`` where the default backend is
    the CPU. Built on the first use (so importing a module starts no backend); attributes such
    as ``lower``, ``trace`` and ``_cache_size`` are the jitted function's."""

    def __init__(self, fun, **jit_kwargs):
        self._fun, self._jit_kwargs, self._jitted = fun, jit_kwargs, None
        self._lock = threading.Lock()  # fits run side by side in threads: build one jitted function

    def _program(self):
        if self._jitted is None:
            with self._lock:
                if self._jitted is None:
                    options = FIT_COMPILER_OPTIONS if jax.default_backend() == "cpu" else {}
                    self._jitted = jax.jit(self._fun, compiler_options=dict(options) or None, **self._jit_kwargs)
        return self._jitted

    def __call__(self, *args, **kwargs):
        return self._program()(*args, **kwargs)

    def __getattr__(self, name):  # only names the instance lacks
        if name in ("_fun", "_jit_kwargs", "_jitted", "_lock"):
            raise AttributeError(name)
        return getattr(self._program(), name)
