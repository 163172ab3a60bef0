"""No import circles: the modules of mof_core, sim_bridge and mof_ros form a directed acyclic
graph when every import counts, the ones inside functions (lazy) and under TYPE_CHECKING too.

A circle that only works because one side imports lazily is still a circle of concepts (which
module is the lower layer?), and one edit away from an ImportError at start-up.
"""

from __future__ import annotations

import ast
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("mof_core", "sim_bridge", "mof_ros")


def module_files() -> dict[str, Path]:
    modules = {}
    for package in PACKAGES:
        for path in (REPO_ROOT / package).rglob("*.py"):
            name = ".".join(path.relative_to(REPO_ROOT).with_suffix("").parts).removesuffix(".__init__")
            modules[name] = path
    return modules


def import_graph(modules: dict[str, Path]) -> dict[str, set[str]]:
    """module → the project modules it imports (``from pkg import name`` counts as pkg.name when
    that is a module, else as pkg)."""

    def resolve(name: str) -> str | None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {name: set() for name in modules}
    for name, path in modules.items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [f"{node.module}.{alias.name}" for alias in node.names]
            else:
                continue
            for target in targets:
                resolved = resolve(target)
                if resolved is not None and resolved != name:
                    graph[name].add(resolved)
    return graph


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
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

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_circle_finder_finds_a_lazy_circle() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert circles(graph) == [["a", "b", "c"]]
    assert circles({"a": {"b"}, "b": set()}) == []


def test_no_import_circles() -> None:
    modules = module_files()
    graph = import_graph(modules)
    assert graph["mof_core.diffusion"] >= {"mof_core.diffusion_config"}  # the graph sees real imports
    assert "mof_core.train.checkpoint" in graph["mof_core.train.loop"]
    found = circles(graph)
    assert not found, "import circles (every import counts, lazy ones too): " + "; ".join(" ↔ ".join(c) for c in found)


def test_low_level_modules_do_not_import_the_layers_above() -> None:
    graph = import_graph(module_files())
    # the diffusion layer owns its config; importing the policy package (build_policy, configs)
    # does not reach into training (checkpoints are loaded by mof_core.train.checkpoint)
    assert not {m for m in graph["mof_core.diffusion"] if m.startswith("mof_core.policy")}
    assert not {m for m in graph["mof_core.policy"] | graph["mof_core.policy.config"] if m.startswith("mof_core.train")}
