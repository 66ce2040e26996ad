"""The module graph the architecture promises (docs/architecture.md), read from the source.

Imports anywhere in a module count (function-local ones too), so a lazy import cannot hide an
edge the layering forbids. Module-level imports must also form no cycle.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("rover_hil", "drivers", "sim_backend")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path, *, top_level_only: bool) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    out: set[str] = set()
    for n in nodes:
        if isinstance(n, ast.Import):
            out.update(a.name for a in n.names)
        elif isinstance(n, ast.ImportFrom) and n.module and n.level == 0:
            # `from pkg import sub` imports the submodule sub (resolved against real modules below)
            out.update(f"{n.module}.{a.name}" for a in n.names)
        elif isinstance(n, ast.If) and top_level_only:  # `if TYPE_CHECKING:` imports are not run
            continue
    return {m for m in out if m.split(".")[0] in PACKAGES}


def _graph(*, top_level_only: bool) -> dict[str, set[str]]:
    """Module -> the modules it imports (a name imported from a module resolves to that module)."""
    raw = {_module_name(p): _imports(p, top_level_only=top_level_only)
           for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}
    out: dict[str, set[str]] = {}
    for mod, deps in raw.items():
        resolved = set()
        for d in deps:
            while d and d not in raw:
                d = d.rpartition(".")[0]
            if d and d != mod:
                resolved.add(d)
        out[mod] = resolved
    return out


GRAPH = _graph(top_level_only=False)


def _offenders(importer_prefix: str, allowed: tuple[str, ...], watched: tuple[str, ...]) -> list[str]:
    bad = []
    for mod, deps in GRAPH.items():
        if mod != importer_prefix and not mod.startswith(importer_prefix + "."):
            continue
        for d in deps:
            if d.startswith(watched) and not d.startswith(allowed):
                bad.append(f"{mod} -> {d}")
    return sorted(bad)


def test_the_graph_was_read() -> None:
    assert len(GRAPH) > 80 and "rover_hil.daemon.loop" in GRAPH
    assert "rover_hil.model" in GRAPH["rover_hil.daemon.loop"]


#: leaves every layer may use: the error root and the LAPACK routines (pure numerics, no I/O)
_LEAVES = ("rover_hil.errors", "rover_hil.lapack")


@pytest.mark.parametrize(("importer", "allowed", "watched", "why"), [
    ("drivers", (), ("rover_hil", "sim_backend"), "the CAN layer stands alone"),
    ("sim_backend", ("rover_hil.config", *_LEAVES), ("rover_hil",),
     "the emulator shares only the typed config and the leaves with the product"),
    ("rover_hil.config", ("rover_hil.config", "rover_hil.errors"), ("rover_hil", "sim_backend"),
     "the config is a leaf"),
    ("rover_hil.model", ("rover_hil.config", *_LEAVES), ("rover_hil", "sim_backend"),
     "the maths has no I/O"),
    ("rover_hil.control", ("rover_hil.config", *_LEAVES, "rover_hil.model", "rover_hil.control"),
     ("rover_hil", "sim_backend"), "the maths has no I/O"),
    ("rover_hil.lapack", ("rover_hil.errors",), ("rover_hil", "sim_backend", "drivers"),
     "the LAPACK routines are a leaf"),
])
def test_layering(importer: str, allowed: tuple[str, ...], watched: tuple[str, ...], why: str) -> None:
    assert _offenders(importer, allowed, watched) == [], why


def test_only_the_sim_part_imports_the_emulator() -> None:
    users = sorted(m for m, deps in GRAPH.items()
                   if m.startswith("rover_hil") and any(d.startswith("sim_backend") for d in deps))
    assert users and all(m.startswith(("rover_hil.sim", "rover_hil.bench")) for m in users), users


def test_module_level_imports_have_no_cycle() -> None:
    graph = _graph(top_level_only=True)
    nodes = set(graph)

    def deps(m: str) -> set[str]:
        return graph[m] & nodes

    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for d in sorted(deps(m)):
            if state.get(d) == 1:
                return stack[stack.index(d):] + [d]
            if d not in state:
                found = visit(d)
                if found:
                    return found
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(nodes):
        if m not in state:
            cycle = visit(m)
            assert cycle is None, " -> ".join(cycle)


@pytest.mark.parametrize(("module", "heavy"), [
    ("rover_hil.replay.run", ("pybullet", "zenoh", "matplotlib")),  # replay: no emulator, no network
    ("rover_hil.daemon.session", ("pybullet", "zenoh", "matplotlib")),  # zenoh only with telemetry on
    ("rover_hil.cli.app", ("pybullet", "zenoh", "matplotlib", "pinocchio")),  # --help stays fast
])
def test_heavy_imports_stay_where_they_are_needed(module: str, heavy: tuple[str, ...]) -> None:
    code = f"import sys, {module}; print(sorted(m for m in {heavy!r} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=ROOT, timeout=120).stdout.strip()
    assert out == "[]", f"{module} imports {out}"
