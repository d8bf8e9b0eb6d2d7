"""Sphinx extension: renders the project's docstring style as reStructuredText.

The docstrings of ``cflow_jax`` are prose with entries of the form ``name: text`` whose
wrapped lines are indented (``help()`` reads them well; reStructuredText calls that an
unexpected indentation)::

    demos: Demos, a list of (T_i, D) arrays or one (T, D) array. key: an int seed or a
        PRNGKey (initialisation, noise; default 0).
    Returns the fitted HMM; ...

A run of such entries becomes a bullet list, one item per entry with its name in code
font, and a wrapped line joins its entry; other lines stay paragraphs. Literal blocks
(a line ending in ``::`` and the indented lines after it) are kept as they are.
"""

from __future__ import annotations

import re

# "demos:", "num_states, seeds:", "feature_low / feature_high:", "Gaussian HMM:", "C-FlowHMM:"
_ENTRY = re.compile(r"^([A-Za-z_][\w\-]*(?:(?: |, | / )[\w\-]+){0,3}):\s+(\S.*)$")


def _indent(line: str) -> int:
    return len(line) - len(line.lstrip())


def to_rst(lines: list[str]) -> list[str]:
    """The docstring's lines (dedented, as autodoc gives them) in reStructuredText."""
    out: list[str] = []
    in_list = False  # the last output line is a bullet item (continuations join it)
    literal = False  # inside a literal block after a '::' line
    for line in lines:
        if not line.strip():
            out.append("")
            in_list = False
            continue
        if literal:
            if _indent(line) > 0:
                out.append(line)
                continue
            literal = False
        if _indent(line) > 0 and out and out[-1].strip():
            out[-1] += " " + line.strip()  # a wrapped line of the entry or paragraph above
        else:
            entry = _ENTRY.match(line.strip())
            if entry:
                if out and out[-1].strip() and not in_list:
                    out.append("")  # a list starts after a blank line
                out.append(f"- ``{entry.group(1)}``: {entry.group(2)}")
                in_list = True
            else:
                if in_list:
                    out.append("")  # prose after a list is a paragraph of its own
                    in_list = False
                out.append(line.strip())
        if out[-1].rstrip().endswith("::"):
            literal = True
            in_list = False
            out.append("")
    return out


def _process(app, what, name, obj, options, lines: list[str]) -> None:
    lines[:] = to_rst(lines)


def setup(app):
    app.connect("autodoc-process-docstring", _process)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
