"""The package layering holds: imports point down, with no circles.

Every ``import`` in the project's modules (at module level or deferred inside a function; not
those under ``if TYPE_CHECKING:``, which never run) is an edge of the import graph. ``activepose_envs`` (the envs and what they are built from) imports
neither ``policies`` nor the applications above both; no set of modules imports one another in
a circle, which would make the order in which they load matter.
"""

from __future__ import annotations

import ast
import pathlib

import networkx as nx

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("activepose_envs", "policies", "benchmarks", "activepose_apps")
#: What each package may import of the others (imports point down).
ALLOWED = {"activepose_envs": set(), "policies": {"activepose_envs"},
           "activepose_apps": {"activepose_envs", "policies"},
           "benchmarks": {"activepose_envs", "policies", "activepose_apps"}}


def _modules() -> dict[str, pathlib.Path]:
    mods = {}
    for pkg in PACKAGES:
        for f in (ROOT / pkg).rglob("*.py"):
            parts = f.relative_to(ROOT).with_suffix("").parts
            mods[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return mods


def _targets(name: str, node: ast.AST, mods: dict[str, pathlib.Path]) -> list[str]:
    """The project modules an import statement of module ``name`` loads."""
    if isinstance(node, ast.Import):
        wanted = [a.name for a in node.names]
    else:
        if node.level:
            base = name.split(".")
            if mods[name].name != "__init__.py":
                base = base[:-1]
            base = base[: len(base) - node.level + 1]
            prefix = ".".join(base + ([node.module] if node.module else []))
        else:
            prefix = node.module or ""
        wanted = [f"{prefix}.{a.name}" if f"{prefix}.{a.name}" in mods else prefix for a in node.names]
    out = []
    for m in wanted:
        while m and m not in mods:
            m = m.rpartition(".")[0]
        if m and m != name and not name.startswith(m + "."):  # a package's own __init__ is not an edge
            out.append(m)
    return out


def _type_checking_only(tree: ast.AST) -> set[int]:
    """ids of the import statements inside ``if TYPE_CHECKING:`` blocks."""
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            out |= {id(n) for stmt in node.body for n in ast.walk(stmt)}
    return out


def _graph() -> nx.DiGraph:
    mods = _modules()
    g = nx.DiGraph()
    for name, path in mods.items():
        g.add_node(name)
        tree = ast.parse(path.read_text(), str(path))
        skip = _type_checking_only(tree)
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)) and id(node) not in skip:
                for t in _targets(name, node, mods):
                    g.add_edge(name, t)
    return g


def test_imports_form_no_circle():
    g = _graph()
    circles = [sorted(c) for c in nx.strongly_connected_components(g) if len(c) > 1]
    assert not circles, "modules that import one another in a circle: " + "; ".join(
        " <-> ".join(c) for c in circles)


def test_packages_import_only_the_layers_below():
    g = _graph()
    wrong = [(a, b) for a, b in g.edges
             if (pa := a.split(".")[0]) != (pb := b.split(".")[0]) and pb not in ALLOWED[pa]]
    assert not wrong, "imports that point up: " + ", ".join(f"{a} -> {b}" for a, b in wrong)


def test_the_graph_sees_the_project():
    g = _graph()
    assert g.has_edge("activepose_envs.envs.estimation", "activepose_envs.placement")
    assert g.has_edge("policies.assessors.embedded", "policies.assessors.embedded_fit")
    assert g.number_of_nodes() > 100


def test_benchmark_scripts_share_helpers_not_each_other():
    """A benchmark script (a module with ``main``) is run, never imported by another one: what
    several need (metrics, the trial runner, the unseen parts) lives in shared modules."""
    g = _graph()
    mods = _modules()
    scripts = {m for m in g if m.startswith("benchmarks.")
               and any(isinstance(n, ast.FunctionDef) and n.name == "main" for n in ast.parse(mods[m].read_text()).body)}
    wrong = [(a, b) for a, b in g.edges if a.startswith("benchmarks.") and b in scripts]
    assert scripts and not wrong, "benchmark scripts imported by others: " + ", ".join(f"{a} -> {b}" for a, b in wrong)
