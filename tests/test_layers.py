"""The layer rule, read from the package's imports (every import, inside functions too).

Layers, from the bottom up (docs/architecture.md), each one or more packages:
  0 data/ (with validation), _utils/, metrics; 1 inference/, emissions/; 2 model/ (hmm,
  parameters); 3 em/ (steps, start, loop); 4 what builds on EM, itself in folders stacked
  bottom up: results/ (what fits return and checkpoints store), storage/ (checkpoints),
  fitting/ (cj.fit, capacity, sweeps, the flow's Gaussian start), then monitor/ and
  transfer/; 5 experiments/, plots/, cli/, sklearn, datasets, save_load (cj.save / cj.load).
A module imports only its own layer and the layers below it, at module level and inside
functions alike, and the imports of the whole package (lazy ones included) form no
cycle, so within a layer too every import points downward. Within layer 4 a folder
imports only the folders below it in ``LAYER_4_FOLDERS``. Exempt: the top-level package's
lazy public-name loader (``cflow_jax/__init__.py``) and the CLI (``cli/__init__.py``).
"""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "cflow_jax"

LAYERS = (
    ("cflow_jax.data", "cflow_jax._utils", "cflow_jax.metrics"),
    ("cflow_jax.inference", "cflow_jax.emissions"),
    ("cflow_jax.model",),
    ("cflow_jax.em",),
    ("cflow_jax.results", "cflow_jax.storage", "cflow_jax.fitting", "cflow_jax.monitor", "cflow_jax.transfer"),
    ("cflow_jax.experiments", "cflow_jax.plots", "cflow_jax.cli", "cflow_jax.sklearn", "cflow_jax.datasets",
     "cflow_jax.save_load", "cflow_jax"),
)
# layer 4's folders from the bottom up (one tuple: folders that may not import each other)
LAYER_4_FOLDERS = (("cflow_jax.results",), ("cflow_jax.storage",), ("cflow_jax.fitting",), ("cflow_jax.monitor", "cflow_jax.transfer"))
EXEMPT = ("cflow_jax", "cflow_jax.cli")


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
                # ``from cflow_jax import em`` imports cflow_jax.em, not the package's public names
                names = ([] if node.module == "cflow_jax" else [node.module]) + [f"{node.module}.{a.name}" for a in node.names]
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


def _layer(module: str) -> int:
    """The layer of a module: the longest listed prefix it falls under (``cflow_jax`` itself: only the package)."""
    best, best_len = None, -1
    for i, members in enumerate(LAYERS):
        for prefix in members:
            under = module == prefix or (prefix != "cflow_jax" and module.startswith(prefix + "."))
            if under and len(prefix) > best_len:
                best, best_len = i, len(prefix)
    assert best is not None, f"{module} is in no layer: add it to LAYERS (and to docs/architecture.md)"
    return best


def _graph(imports: dict, top_level_only: bool) -> dict:
    graph = {m: {_real(n, imports) for n, top in found if top or not top_level_only} - {None, m} for m, found in imports.items()}
    # a package's __init__ importing its own submodules (or a submodule its package) is not a cycle through them
    return {m: {d for d in deps if not (d.startswith(m + ".") or m.startswith(d + "."))} for m, deps in graph.items()}


def _cycles(graph: dict) -> list:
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
    return cycles


def test_every_module_is_in_a_layer():
    for module in _imports():
        _layer(module)


def test_no_import_points_up_a_layer_even_inside_functions():
    imports = _imports()
    bad = []
    for module, found in imports.items():
        if module in EXEMPT:
            continue
        for name, top in found:
            target = _real(name, imports)
            if target and target != module and _layer(target) > _layer(module):
                bad.append(f"{module} imports {target} ({'module level' if top else 'inside a function'})")
    assert not bad, bad


def _folder_rank(module: str):
    for rank, folders in enumerate(LAYER_4_FOLDERS):
        if any(module == f or module.startswith(f + ".") for f in folders):
            return rank, next(f for f in folders if module == f or module.startswith(f + "."))
    return None


def test_layer_4_folders_import_only_folders_below_them():
    """results/ < storage/ < fitting/ < monitor/, transfer/: no folder of layer 4 imports a folder
    beside or above it (the cj.save / cj.load dispatcher is in save_load, layer 5)."""
    imports = _imports()
    bad = []
    for module, found in imports.items():
        mine = _folder_rank(module)
        if mine is None:
            continue
        for name, _ in found:
            target = _real(name, imports)
            theirs = _folder_rank(target) if target else None
            if theirs is not None and theirs[1] != mine[1] and theirs[0] >= mine[0]:
                bad.append(f"{module} imports {target}")
    assert not bad, bad


def test_lower_layers_import_nothing_above_them():
    imports = _imports()
    allowed = {
        "cflow_jax.data": ("cflow_jax.data", "cflow_jax._utils.process_state", "cflow_jax._utils.host_arrays"),
        "cflow_jax.inference": ("cflow_jax.inference", "cflow_jax.data", "cflow_jax._utils"),
        "cflow_jax.inference.parallel": ("cflow_jax.inference", "cflow_jax.data"),
        "cflow_jax.emissions": ("cflow_jax.emissions", "cflow_jax.data", "cflow_jax._utils.process_state"),
        "cflow_jax.em": ("cflow_jax.em", "cflow_jax.model.hmm", "cflow_jax.emissions", "cflow_jax.inference", "cflow_jax.data", "cflow_jax._utils"),
    }
    bad = []
    for module, found in imports.items():
        for prefix, ok in allowed.items():
            if module == prefix or module.startswith(prefix + ".") or module.startswith(prefix + "_"):
                for name, _ in found:
                    target = _real(name, imports)
                    if target and not target.startswith(ok):
                        bad.append(f"{module} imports {target}")
    assert not bad, bad  # em knows no storage (checkpoint) and no capacity search


def test_no_import_cycle_at_module_level():
    graph = _graph(_imports(), top_level_only=True)
    graph = {m: deps - {"cflow_jax"} for m, deps in graph.items()}
    assert not _cycles(graph), _cycles(graph)


def test_no_import_cycle_with_lazy_imports():
    graph = _graph(_imports(), top_level_only=False)
    graph = {m: deps for m, deps in graph.items() if m not in EXEMPT}
    assert not _cycles(graph), _cycles(graph)
