"""Sphinx extension: the public names of ``cflow_jax`` are all documented, each with a docstring.

The public names are the lazy loader's ``_NAMES`` map and the ``_MODULES`` of
``cflow_jax/__init__.py``. When the builder starts, it warns (and so, under ``-W``, as
``make docs`` builds, the build fails) if

* a public name has no docstring of its own (a dataclass's generated ``Name(field, ...)``
  signature does not count), or a public module or one of its public functions and
  classes has none;
* docs/api.md does not document every public name with an ``auto...:: cflow_jax.NAME``
  directive, or documents a ``cflow_jax.NAME`` that is not public.
"""

from __future__ import annotations

import importlib
import inspect
import re
from pathlib import Path

API_PAGE = Path(__file__).resolve().parents[1] / "api.md"
_DOCUMENTED = re.compile(r"^\s*(?:\.\. )?auto(?:function|class|module|exception|data)::\s*cflow_jax\.(\w+)\s*$", re.M)


def public_names() -> tuple[dict[str, object], dict[str, object]]:
    """({name: object} of the public names in _NAMES, {name: module} of _MODULES)."""
    import cflow_jax

    names = {name: getattr(cflow_jax, name) for name in cflow_jax._NAMES}
    modules = {name: importlib.import_module(f"cflow_jax.{name}") for name in cflow_jax._MODULES}
    return names, modules


def own_docstring(obj) -> str:
    """The object's own docstring ('' when it has none: not inherited, not a generated signature)."""
    doc = obj.__dict__.get("__doc__") if inspect.isclass(obj) else getattr(obj, "__doc__", None)
    doc = (doc or "").strip()
    name = getattr(obj, "__name__", "")
    if inspect.isclass(obj) and re.fullmatch(rf"{re.escape(name)}\(.*\)", doc, re.S):
        return ""  # dataclasses and NamedTuples write their signature when the class has no docstring
    return doc


def _module_members(module) -> dict[str, object]:
    """Public functions and classes of a public module (its __all__, else what it imports or defines)."""
    names = getattr(module, "__all__", None) or [n for n in vars(module) if not n.startswith("_")]
    members = {n: getattr(module, n) for n in names}
    return {n: m for n, m in members.items() if inspect.isfunction(m) or inspect.isclass(m)}


def missing_docstrings() -> list[str]:
    """'cflow_jax.NAME' of every public name, module or module member without a docstring."""
    names, modules = public_names()
    missing = [f"cflow_jax.{n}" for n, obj in names.items() if not own_docstring(obj)]
    for name, module in modules.items():
        if not (module.__doc__ or "").strip():
            missing.append(f"cflow_jax.{name}")
        missing += [f"cflow_jax.{name}.{n}" for n, m in _module_members(module).items() if not own_docstring(m)]
    return missing


def api_page_mismatch(text: str) -> tuple[list[str], list[str]]:
    """(public names docs/api.md does not document, names it documents that are not public)."""
    names, modules = public_names()
    public = set(names) | set(modules)
    documented = set(_DOCUMENTED.findall(text))
    return sorted(public - documented), sorted(documented - public)


def _check(app) -> None:
    from sphinx.util import logging  # only the build needs Sphinx: the tests import this module without it

    problems = []
    missing = missing_docstrings()
    if missing:
        problems.append("public names without a docstring: " + ", ".join(missing))
    absent, unknown = api_page_mismatch(API_PAGE.read_text())
    if absent:
        problems.append("public names not documented in docs/api.md (add an autofunction / autoclass): " + ", ".join(absent))
    if unknown:
        problems.append("docs/api.md documents names that are not public in cflow_jax/__init__.py: " + ", ".join(unknown))
    for problem in problems:
        logging.getLogger(__name__).warning(problem, type="cflow_jax", subtype="public_api")


def setup(app):
    app.connect("builder-inited", _check)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
