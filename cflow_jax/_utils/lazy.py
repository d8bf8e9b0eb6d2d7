"""Packages that were one module: the old module's names, loaded on first use from where they live now.

``cflow_jax.em`` was a module and is a package holding ``em/loop.py`` beside ``em/steps.py`` and
``em/start.py``; ``from cflow_jax import em; em.fit(...)`` and ``cj.monitor.FEATURE_SETS`` still work
because such a package's ``__init__`` is ``__getattr__, __dir__ = module_names(__name__, "loop")``.
Nothing is imported before a name is asked for, so importing one module of the package (e.g.
``cflow_jax.monitor.defaults``, which needs no jax) loads no other.
"""

from __future__ import annotations

import importlib
import pkgutil


def module_names(package: str, module: str):
    """``(__getattr__, __dir__)`` of the package ``package`` that holds its former self as ``package.module``.

    A name of one of the package's modules imports that module; any other name is looked up in
    ``package.module`` (imported on first use), as it was when ``package`` was that one module.
    """
    target = f"{package}.{module}"
    found: dict[str, frozenset] = {}  # filled once by one assignment: a thread never sees it half made

    def __getattr__(name: str):
        if "submodules" not in found:
            found["submodules"] = frozenset(m.name for m in pkgutil.iter_modules(importlib.import_module(package).__path__))
        if name in found["submodules"]:
            return importlib.import_module(f"{package}.{name}")
        try:
            return getattr(importlib.import_module(target), name)
        except AttributeError:
            raise AttributeError(f"module {package!r} has no attribute {name!r}") from None

    def __dir__():
        return sorted(set(vars(importlib.import_module(package))) | set(dir(importlib.import_module(target))))

    return __getattr__, __dir__
