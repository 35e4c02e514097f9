"""The package's import graph: no cycles (imports inside functions included), and the one-way flow of the
design -- physics modules never import the run loop, the command line, files or configuration.

The graph is read from the source with ``ast`` (every ``import`` / ``from ... import`` statement anywhere in a
module, at any depth), so a cycle hidden in a function body fails here although Python would run it."""
import ast
from pathlib import Path

import jaxsph

PACKAGE = Path(jaxsph.__file__).parent

#: the modules that compute physics or numerics from arrays; they must not reach the edges below
PHYSICS = ("kernels", "space", "neighbours", "cells", "pairwise", "density", "gradients", "eos", "viscosity",
           "gravity", "hydro", "integrate", "timebins", "cooling", "star_formation", "feedback", "cosmology",
           "walls")
EDGES = ("runner", "cli", "sweep", "info", "output", "io", "config", "restart", "calibrate", "differentiable")


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(["jaxsph", *parts])


def is_package(name: str) -> bool:
    return (PACKAGE.joinpath(*name.split(".")[1:]) / "__init__.py").exists()


def exists(name: str) -> bool:
    rel = name.split(".")[1:]
    return name == "jaxsph" or is_package(name) or PACKAGE.joinpath(*rel).with_suffix(".py").exists()


def imports_of(path: Path) -> set[str]:
    """The jaxsph modules ``path`` imports, resolved to module names (a ``from X import y`` where y is a
    submodule counts as an import of X.y)."""
    here = module_name(path)
    base = here if path.name == "__init__.py" else here.rsplit(".", 1)[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("jaxsph"))
        elif (isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) == "import_module"
              and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            name = node.args[0].value   # importlib.import_module(".sweep", "jaxsph") hides an import too
            out.add(base + name if name.startswith(".") else name)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                anchor = base.split(".")
                anchor = anchor[:len(anchor) - (node.level - 1)]
                target = ".".join(anchor + ([node.module] if node.module else []))
            elif node.module and node.module.split(".")[0] == "jaxsph":
                target = node.module
            else:
                continue
            subs = [f"{target}.{a.name}" for a in node.names if exists(f"{target}.{a.name}")]
            out.update(subs)
            if len(subs) < len(node.names) and target != "jaxsph":
                out.add(target)
    while True:   # a name that is not a module file (a function of a module) -> that module
        fixed = {n if exists(n) else n.rsplit(".", 1)[0] for n in out}
        if fixed == out:
            break
        out = fixed
    out.discard(here)
    out.discard("jaxsph")   # the lazy public API resolves names on use; the package itself imports nothing
    return out


def graph() -> dict[str, set[str]]:
    return {module_name(p): imports_of(p) for p in PACKAGE.rglob("*.py")}


def cycles(g: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in g.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(g):
        if v not in index:
            visit(v)
    return out


def test_the_graph_is_read_correctly():
    """The reader sees imports inside functions and resolves relative ones (so the tests below can fail)."""
    g = graph()
    assert "jaxsph.cli" in g["jaxsph.__main__"]
    assert "jaxsph.kernels" in g["jaxsph.density"]
    assert "jaxsph.runner" in g["jaxsph.differentiable"]   # imported inside a function
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_cycles():
    assert cycles(graph()) == []


def test_physics_modules_do_not_import_the_edges():
    g = graph()
    bad = []
    for mod, deps in g.items():
        top = mod.split(".")[1] if "." in mod else ""
        if top in PHYSICS:
            bad += [f"{mod} -> {d}" for d in deps if d.split(".")[1] in EDGES]
    assert bad == []
