"""No import cycle inside ``bridge`` or ``thex_sitl``, nor through both (the command line once
went thex_sitl.cli → bridge.cli → bridge.cli_options → thex_sitl.cli), and no upward import (core
→ bridge, but for the ``thex-sitl`` command registering the bridge's subcommands), counting
every import: at module level, inside functions and under ``TYPE_CHECKING``."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path, name: str, known: set[str]) -> set[str]:
    """Modules of ``known`` that ``path`` (module ``name``) imports anywhere in its text."""
    tree = ast.parse(path.read_text(), str(path))
    pkg = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: set[str] = set()

    def add(target: str) -> None:
        # "a.b.c" imports a.b.c (and runs a.b's and a's __init__, which are not edges we count:
        # a package's __init__ is imported by every submodule)
        while target and target not in known:
            target = target.rpartition(".")[0]
        if target and target != name:
            out.add(target)

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                add(alias.name)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            for alias in node.names:  # "from bridge import codec" imports bridge.codec
                sub = f"{mod}.{alias.name}"
                add(sub if sub in known else mod)
    return out


def import_graph(*packages: str) -> dict[str, set[str]]:
    files = {(_module_name(p)): p for pkg in packages for p in (ROOT / pkg).rglob("*.py")}
    known = set(files)
    return {name: _imports(path, name, known) for name, path in files.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``graph`` (as a list of modules, the first repeated at the end)."""
    WHITE, GREY, BLACK = 0, 1, 2
    colour = dict.fromkeys(graph, WHITE)
    stack: list[str] = []

    def visit(u: str) -> list[str] | None:
        colour[u] = GREY
        stack.append(u)
        for v in sorted(graph.get(u, ())):
            if colour.get(v) == GREY:
                return [*stack[stack.index(v) :], v]
            if colour.get(v) == WHITE and (c := visit(v)) is not None:
                return c
        stack.pop()
        colour[u] = BLACK
        return None

    for u in sorted(graph):
        if colour[u] == WHITE and (c := visit(u)) is not None:
            return c
    return None


def test_the_cycle_finder_finds_a_cycle_through_a_function_import(tmp_path: Path) -> None:
    # the finder itself: a cycle closed only by an import inside a function, or under
    # TYPE_CHECKING, is a cycle
    graph = {"p.a": {"p.b"}, "p.b": {"p.c"}, "p.c": {"p.a"}, "p.d": {"p.a"}}
    assert find_cycle(graph) == ["p.a", "p.b", "p.c", "p.a"]
    assert find_cycle({"p.a": {"p.b"}, "p.b": set()}) is None
    src = (
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from p import b\n"
        "def f():\n    from .c import x\n"
    )
    (tmp_path / "a.py").write_text(src)
    assert _imports(tmp_path / "a.py", "p.a", {"p.a", "p.b", "p.c"}) == {"p.b", "p.c"}


@pytest.mark.parametrize("package", ["bridge", "thex_sitl"])
def test_no_import_cycle(package: str) -> None:
    cycle = find_cycle(import_graph(package))
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


# The one exception: the ``thex-sitl`` command (thex_sitl/cli.py) registers the bridge's
# subcommands (bridge.cli.add_commands), the composition root of the two packages.
COMMAND = "thex_sitl.cli"


def test_no_import_cycle_through_both_packages() -> None:
    cycle = find_cycle(import_graph("thex_sitl", "bridge"))
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_the_cycle_finder_sees_a_cycle_through_the_command_line() -> None:
    # the joint graph as it was: the one allowed core → bridge edge closes a cycle when a
    # bridge module imports the command back
    graph = import_graph("thex_sitl", "bridge")
    graph["bridge.cli_options"] = graph["bridge.cli_options"] | {COMMAND}
    assert find_cycle(graph) is not None


def test_the_core_imports_nothing_of_the_bridge() -> None:
    graph = import_graph("thex_sitl", "bridge")
    upward = sorted(
        f"{a} -> {b}"
        for a, deps in graph.items()
        if a.startswith("thex_sitl") and a != COMMAND
        for b in deps
        if b.startswith("bridge")
    )
    assert upward == []
    assert graph[COMMAND] & {b for b in graph if b.startswith("bridge")} == {"bridge.cli"}


def test_no_private_name_is_imported_from_another_package() -> None:
    """``from thex_sitl.cli import _add_run_options`` in bridge (as the CLI once did): a private
    helper is its module's own; what another package needs is public."""
    crossing = []
    for pkg in ("thex_sitl", "bridge"):
        for path in (ROOT / pkg).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.ImportFrom) and not node.level and node.module:
                    other = node.module.split(".")[0]
                    if other in ("thex_sitl", "bridge") and other != pkg:
                        crossing += [
                            f"{_module_name(path)}: from {node.module} import {a.name}"
                            for a in node.names
                            if a.name.startswith("_")
                        ]
    assert crossing == []
