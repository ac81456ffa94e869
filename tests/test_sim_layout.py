"""The sim's module layout (docs/sim.md, "Layout"): imports go one way, a vehicle never imports
the fleet, `sim` imports only `fleet` and the pure core, and no attribute is probed by `hasattr`.
Read from the source with :mod:`ast` (type-only imports count too)."""

from __future__ import annotations

import ast
from pathlib import Path

SIM = Path(__file__).resolve().parent.parent / "sim"
CORE = {"fgwp_mav.radio", "fgwp_mav.scenario", "fgwp_mav.types"}
FLEET_USERS = {"sim.fleet", "sim.config", "sim.runner"}  # may import sim.fleet


def _imports(path: Path) -> set[str]:
    """Every module ``path`` imports, absolute names (``from .x import y`` -> ``sim.x``)."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = "sim" + ("." + node.module if node.module else "")
                out.update([base] if node.module else [f"sim.{a.name}" for a in node.names])
            elif node.module:
                out.add(node.module)
    return out


def _graph() -> dict[str, set[str]]:
    mods = {f"sim.{p.stem}": p for p in SIM.glob("*.py") if p.stem != "__init__"}
    return {m: {i for i in _imports(p) if i in mods} for m, p in mods.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``graph`` (None: it is acyclic)."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for m in sorted(graph.get(n, ())):
            if state.get(m) == 1:
                return stack[stack.index(m) :] + [m]
            if m not in state and (c := visit(m)) is not None:
                return c
        state[n] = 2
        stack.pop()
        return None

    for n in sorted(graph):
        if n not in state and (c := visit(n)) is not None:
            return c
    return None


def _reachable(graph: dict[str, set[str]], start: str) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        for m in graph.get(todo.pop(), ()):
            if m not in seen:
                seen.add(m)
                todo.append(m)
    return seen


def test_the_cycle_finder_finds_cycles() -> None:
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set(), "c": {"a", "b"}}) is None


def test_sim_imports_form_no_cycle() -> None:
    g = _graph()
    assert {
        "sim.vehicle",
        "sim.params",
        "sim.commands",
        "sim.modes",
        "sim.telemetry",
        "sim.mission",
        "sim.endpoint",
        "sim.state",
        "sim.context",
    } <= set(g)
    assert find_cycle(g) is None


def test_a_vehicle_never_imports_the_fleet() -> None:
    g = _graph()
    assert "sim.fleet" in _reachable(
        g, "sim.runner"
    )  # the walk does see the fleet where it is imported
    for m in g:
        if m not in FLEET_USERS:
            assert "sim.fleet" not in _reachable(g, m) | {m}, f"{m} imports sim.fleet"


def test_sim_imports_only_fleet_and_the_pure_core() -> None:
    for p in SIM.glob("*.py"):
        mod = f"sim.{p.stem}"
        project = {i for i in _imports(p) if i.split(".")[0] == "fgwp_mav"}
        assert project <= CORE, f"{mod} imports {sorted(project - CORE)}"


def test_no_hasattr_probing_in_sim() -> None:
    for p in SIM.glob("*.py"):
        calls = [
            n.lineno
            for n in ast.walk(ast.parse(p.read_text()))
            if isinstance(n, ast.Call) and isinstance(n.func, ast.Name) and n.func.id == "hasattr"
        ]
        assert not calls, f"{p.name}: hasattr at lines {calls}"
