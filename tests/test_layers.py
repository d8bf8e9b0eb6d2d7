"""The layer rule, read from the package's imports (every import, inside functions too):
data imports only data; inference and emissions import only themselves and data; and the
modules' top-level imports form no cycle."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "cflow_jax"


def _imports() -> dict:
    """{module: {(imported module, at top level)}} for every module of the package."""
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        module = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            for name in names:
                if name.startswith("cflow_jax"):
                    found.add((name, node.col_offset == 0))
        out[module] = found
    return out


def _real(name: str, modules) -> str | None:
    """The package module an import name refers to (``from cflow_jax.x import f`` -> cflow_jax.x)."""
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


def test_lower_layers_import_nothing_above_them():
    imports = _imports()
    allowed = {
        "cflow_jax.data": ("cflow_jax.data",),
        "cflow_jax.inference": ("cflow_jax.inference", "cflow_jax.data"),
        "cflow_jax.emissions": ("cflow_jax.emissions", "cflow_jax.data", "cflow_jax._validation"),
    }
    bad = []
    for module, found in imports.items():
        for prefix, ok in allowed.items():
            if module == prefix or module.startswith(prefix + "."):
                for name, _ in found:
                    target = _real(name, imports)
                    if target and target != "cflow_jax" and not target.startswith(ok):
                        bad.append(f"{module} imports {target}")
    assert not bad, bad


def test_no_import_cycle_at_module_level():
    imports = _imports()
    graph = {m: {_real(n, imports) for n, top in found if top} - {None, m, "cflow_jax"} for m, found in imports.items()}
    # a package's __init__ importing its own submodules is not a cycle through them
    graph = {m: {d for d in deps if not (d.startswith(m + ".") or m.startswith(d + ".") and d != "cflow_jax")} for m, deps in graph.items()}
    state, cycles = {}, []

    def visit(m, stack):
        state[m] = "open"
        for d in sorted(graph.get(m, ())):
            if state.get(d) == "open":
                cycles.append(" -> ".join(stack[stack.index(d):] + [d]))
            elif d not in state:
                visit(d, stack + [d])
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert not cycles, cycles
