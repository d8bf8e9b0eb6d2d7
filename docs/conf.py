"""Sphinx configuration of the cflow_jax documentation (``make docs``).

The source directory is the repository root, so README.md, docs/ and the notebooks in
notebooks/ are built as they are and their relative links and image paths are the same
on a code host and in the built site. Only the files ``include_patterns`` names are read.
Strict build: ``sphinx-build -W --keep-going -n -c docs . docs/_build/html`` (warnings are
errors, every cross-reference must resolve); ``_ext/public_api.py`` warns, and so fails it, when a
public name of ``cflow_jax`` has no docstring or is missing from docs/api.md.
"""

import os
import sys

DOCS = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(DOCS))  # the package from this checkout
sys.path.insert(0, os.path.join(DOCS, "_ext"))
os.environ.setdefault("JAX_PLATFORMS", "cpu")  # autodoc imports the package: no accelerator needed

project = "cflow_jax"
author = "the cflow_jax authors"
copyright = "2025, " + author
from cflow_jax import __version__ as release  # noqa: E402

extensions = [
    "myst_nb",  # Markdown pages (MyST) and notebooks (.ipynb, rendered with their committed outputs)
    "sphinx.ext.autodoc",
    "docstring_style",
    "public_api",
]

root_doc = "docs/index"
include_patterns = ["README.md", "docs/**.md", "notebooks/*.ipynb"]
exclude_patterns = ["docs/_build", "**/.ipynb_checkpoints"]

# Notebooks are committed executed (tests/test_notebooks.py re-runs them and compares): render, never run.
nb_execution_mode = "off"
nb_execution_raise_on_error = True
nb_merge_streams = True
myst_heading_anchors = 3  # links to a heading of another page: page.md#heading-slug

# Docstrings are prose that give shapes; annotations would be unresolved references under -n.
autodoc_typehints = "none"
autodoc_member_order = "bysource"
autodoc_default_options = {"members": True}

nitpicky = True

html_theme = "sphinx_book_theme"
html_title = "cflow_jax"
html_theme_options = {"show_toc_level": 2}
html_extra_path = ["_root"]  # index.html at the top of the site: a redirect to docs/index.html
