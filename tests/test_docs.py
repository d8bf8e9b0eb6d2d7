"""The documentation's own checks (docs/_ext): every public name has a docstring and a place on
the API page, and the docstring style renders as reStructuredText. ``make docs`` builds the site
strictly (CI runs it); these tests keep the checks themselves honest and fast."""

import dataclasses
import re
import sys
from pathlib import Path
from typing import NamedTuple

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "docs" / "_ext"))

import docstring_style  # noqa: E402
import public_api  # noqa: E402


def test_every_public_name_has_a_docstring_and_is_on_the_api_page():
    assert public_api.missing_docstrings() == []
    assert public_api.api_page_mismatch(public_api.API_PAGE.read_text()) == ([], [])


def test_a_generated_signature_is_no_docstring():
    @dataclasses.dataclass
    class Plain:
        x: int

    class Pair(NamedTuple):
        a: int

    @dataclasses.dataclass
    class Documented:
        """A documented dataclass."""

        x: int

    def bare():
        pass

    assert public_api.own_docstring(Plain) == ""
    assert public_api.own_docstring(Pair) == ""
    assert public_api.own_docstring(bare) == ""
    assert public_api.own_docstring(Documented) == "A documented dataclass."


def test_the_api_page_check_names_what_is_missing_and_what_is_not_public():
    text = public_api.API_PAGE.read_text().replace(".. autofunction:: cflow_jax.fit\n", "")
    text += "\n.. autofunction:: cflow_jax.not_a_public_name\n"
    assert public_api.api_page_mismatch(text) == (["fit"], ["not_a_public_name"])


def test_name_entries_become_a_list_and_wrapped_lines_join_them():
    doc = [
        "Fits a model.",
        "",
        "demos: a list of (T_i, D) arrays. key: an int seed or a",
        "    PRNGKey (default 0).",
        "num_states, seeds: the grid.",
        "Returns the fitted HMM; ``model.info`` says how",
        "the fit went. A checkpoint is a directory::",
        "",
        "    model/",
        "      arrays",
        "",
        "Done.",
    ]
    assert docstring_style.to_rst(doc) == [
        "Fits a model.",
        "",
        "- ``demos``: a list of (T_i, D) arrays. key: an int seed or a PRNGKey (default 0).",
        "- ``num_states, seeds``: the grid.",
        "",
        "Returns the fitted HMM; ``model.info`` says how",
        "the fit went. A checkpoint is a directory::",
        "",
        "",
        "    model/",
        "      arrays",
        "",
        "Done.",
    ]


def test_every_page_of_docs_is_in_a_table_of_contents():
    index = (ROOT / "docs" / "index.md").read_text()
    tocs = re.findall(r"```\{toctree\}\n(.*?)```", index, re.S)
    entries = {line.strip() for toc in tocs for line in toc.splitlines() if line.strip() and not line.startswith(":")}
    assert "*" in entries and "evidence/*" in entries  # pages added later are picked up without an edit
    assert any(e.endswith("</README>") for e in entries)
    notebooks = (ROOT / "docs" / "notebooks.md").read_text()
    assert "/notebooks/*" in notebooks


def test_the_docs_checks_import_without_sphinx():
    # `make test` after `make venv` alone has no Sphinx (only `make docs` installs it).
    import subprocess

    code = ("import sys\n"
            "class NoSphinx:  # Sphinx not installed: its import fails (a None in sys.modules would trip scipy, which cj.sklearn imports)\n"
            "    @staticmethod\n"
            "    def find_spec(name, path=None, target=None):\n"
            "        if name.partition('.')[0] == 'sphinx':\n"
            "            raise ModuleNotFoundError(f'No module named {name!r}', name=name)\n"
            "sys.meta_path.insert(0, NoSphinx); sys.path.insert(0, 'docs/_ext')\n"
            "import public_api, docstring_style; print(public_api.missing_docstrings())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "[]"


_STATED_DEFAULT = re.compile(r"<!-- default: ([\w.]+?)(?:\[(\d+)\])? -->`([^`]*)`")
USER_PAGES = ("monitoring", "cli", "your_data")


def _code_value(path: str, index):
    import importlib

    parts = path.split(".")
    for cut in range(len(parts) - 1, 0, -1):
        try:
            value = importlib.import_module(".".join(parts[:cut]))
        except ImportError:
            continue
        for name in parts[cut:]:
            value = getattr(value, name)
        return value if index is None else value[int(index)]
    raise ImportError(path)


def test_every_default_a_page_states_is_the_codes():
    """A page states a default as <!-- default: module.CONSTANT -->`value`: the value must be the code's."""
    pages = sorted((ROOT / "docs").rglob("*.md")) + [ROOT / "README.md"]
    stated = {}
    for page in pages:
        for path, index, text in _STATED_DEFAULT.findall(page.read_text()):
            stated.setdefault(page.stem, []).append(path)
            assert text == str(_code_value(path, index or None)), f"{page.relative_to(ROOT)} states {path} = {text!r}"
    for page in USER_PAGES:  # the pages that state the monitor's default evidence
        assert "cflow_jax.monitor.defaults.DEFAULT_CROSS_FIT_SET" in stated.get(page, []), page


def test_the_docs_speak_of_the_library_alone():
    """No page speaks of issues: a user page says how to do a thing, an evidence page reports a measurement."""
    word = re.compile(r"\bissues?\b", re.I)
    for page in sorted((ROOT / "docs").rglob("*.md")) + [ROOT / "README.md"]:
        hits = [i + 1 for i, line in enumerate(page.read_text().splitlines()) if word.search(line)]
        assert not hits, f"{page.relative_to(ROOT)} speaks of issues on lines {hits}"


HOW_TO_PAGES = ("your_data", "models", "monitoring", "transfer", "sweeps", "cli", "tour", "robot_data")
USER_PAGE_WORDS = 1200


def test_user_pages_say_how_in_at_most_about_1200_words():
    """User pages say what to do and the defaults; measurements live on the evidence pages."""
    long = {}
    for name in HOW_TO_PAGES:
        text = re.sub(r"```.*?```", "", (ROOT / "docs" / f"{name}.md").read_text(), flags=re.S)  # code is not prose
        words = len(text.split())
        if words > USER_PAGE_WORDS:
            long[name] = words
    assert not long, f"user pages over {USER_PAGE_WORDS} words (move measurements to docs/evidence/): {long}"
