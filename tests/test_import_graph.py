"""The package's import graph, read with ast from the source (nothing is imported): no module imports
itself through others, no subpackage reaches up into a later layer, and the lazy imports inside functions
count like any other."""

from __future__ import annotations

import ast
import functools
from collections import defaultdict
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "hmdlib"

# The layers bottom up (README "Layout"): a module may import its own subpackage and the layers before it.
# The top-level modules (errors, atomic_write, checkpoint_io, ...) are the foundation, "hmdlib"; __main__
# (``python -m hmdlib``) is the top.
# Subpackages not listed here are only checked for circles.
LAYERS = (
    "hmdlib",
    "geometry",
    "skeleton",
    "data",
    "models",
    "headset",
    "objective",
    "training",
    "evaluation",
    "inference",
    "course",
    "experiments",
    "plots",
    "cli",
    "__main__",
)


def _modules() -> dict[str, tuple[Path, bool]]:
    """Dotted module name -> (file, is a package's __init__)."""
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        is_package = parts[-1] == "__init__"
        out[".".join(parts[:-1] if is_package else parts)] = (path, is_package)
    return out


@functools.lru_cache(maxsize=1)
def import_graph() -> dict[str, set[str]]:
    """Module -> the hmdlib modules it imports anywhere in its source (``from a import b`` counts as an import
    of ``a.b`` when that is a module, else of ``a``)."""
    modules = _modules()
    graph: dict[str, set[str]] = defaultdict(set)
    for name, (path, is_package) in modules.items():
        package = name if is_package else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                graph[name].update(a.name for a in node.names if a.name.split(".")[0] == "hmdlib")
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[: len(package.split(".")) - node.level + 1]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                if target.split(".")[0] != "hmdlib":
                    continue
                for alias in node.names:
                    sub = f"{target}.{alias.name}"
                    graph[name].add(sub if sub in modules else target)
        graph[name].discard(name)
    return dict(graph)


def _cycles(nodes, edges) -> list[list[str]]:
    """The strongly connected components of more than one node (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(nodes):
        if v not in index:
            visit(v)
    return found


def _layer(module: str) -> str:
    """The subpackage of a module; "hmdlib" for the top-level modules, "__main__" for ``python -m hmdlib``."""
    parts = module.split(".")
    if len(parts) > 1 and (parts[1] == "__main__" or (PACKAGE / parts[1]).is_dir()):
        return parts[1]
    return "hmdlib"


def test_no_module_imports_itself_through_others():
    graph = import_graph()
    circles = _cycles(set(graph) | {m for t in graph.values() for m in t}, graph)
    assert not circles, f"modules that import each other (directly or through others): {circles}"


def test_subpackages_form_no_circle():
    graph = import_graph()
    between: dict[str, set[str]] = defaultdict(set)
    for source, targets in graph.items():
        between[_layer(source)].update(_layer(t) for t in targets if _layer(t) != _layer(source))
    circles = _cycles(set(between), between)
    assert not circles, f"subpackages that import each other: {circles}"


def test_no_arrow_from_a_lower_layer_to_a_higher_one():
    rank = {layer: i for i, layer in enumerate(LAYERS)}
    upward = sorted(
        f"{source} -> {target}"
        for source, targets in import_graph().items()
        for target in targets
        if _layer(source) in rank and _layer(target) in rank and rank[_layer(target)] > rank[_layer(source)]
    )
    assert not upward, f"imports from a lower layer into a higher one (LAYERS): {upward}"


def test_the_checker_sees_lazy_imports_and_circles():
    """The graph includes imports inside functions, and _cycles finds a circle of any length."""
    graph = import_graph()
    assert "hmdlib.data.retarget" in graph["hmdlib.data.bvh"]  # load_bvh's import is at the top now
    assert "hmdlib.data.bvh_parser" in graph["hmdlib.data.retarget"]
    assert "hmdlib.checkpoint_io" in graph["hmdlib.models.vae"]
    assert _cycles({"a", "b", "c"}, {"a": {"b"}, "b": {"c"}, "c": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a", "b"}, {"a": {"b"}}) == []
