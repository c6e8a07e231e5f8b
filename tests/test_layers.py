"""The layout is the architecture: imports point down the layers, no module cycle, a pure core.

Layers, lowest first (../README.md, Layout): pointd.core < pointd.runtime < pointd.client <
pointd.dashboard < drivers <
pointd.record < pointd.sim < pointd.cli. A module may import its own layer and the ones below;
every import counts, also those inside functions (a lazy import is still a dependency). The
core may not import anything that does I/O, reads a clock or runs an event loop.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYERS = (
    "pointd.core", "pointd.runtime", "pointd.client", "pointd.dashboard", "drivers", "pointd.record",
    "pointd.sim", "pointd.cli",
)  # fmt: skip
#: Modules that do I/O, read a clock or schedule work: never in the pure core.
IMPURE = {
    "asyncio", "socket", "selectors", "subprocess", "threading", "multiprocessing", "time",
    "datetime", "os", "io", "pathlib", "tempfile", "shutil", "signal", "zenoh", "bleak",
    "bumble", "cflib", "pymavlink", "serial", "mcap", "foxglove", "websockets", "click",
}  # fmt: skip


def _modules() -> dict[str, Path]:
    mods = {}
    for top in ("pointd", "drivers"):
        for path in (ROOT / top).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join(parts)] = path
    return mods


MODULES = _modules()


def _imports(name: str, path: Path) -> list[tuple[str, int]]:
    """Every module `name` imports (absolute names, with the line), at any depth of the code."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, *([base] if base else [])])
            out.append((base, node.lineno))
            # `from pointd.core import feedback` imports the submodule pointd.core.feedback
            out += [(f"{base}.{a.name}", node.lineno) for a in node.names if f"{base}.{a.name}" in MODULES]
    return out


def _layer(module: str) -> int | None:
    for i, prefix in enumerate(LAYERS):
        if module == prefix or module.startswith(prefix + "."):
            return i
    return None


def _internal(target: str) -> str | None:
    """The project module an import names (the longest known prefix), if it is ours."""
    while target:
        if target in MODULES:
            return target
        target = target.rpartition(".")[0]
    return None


def test_every_module_has_a_layer() -> None:
    loose = [m for m in MODULES if _layer(m) is None and m not in ("pointd", "pointd.__main__", "drivers")]
    assert loose == [], f"modules outside the layers {LAYERS}: {loose}"


def test_no_upward_import() -> None:
    bad = []
    for name, path in MODULES.items():
        mine = _layer(name)
        if mine is None:
            continue
        for target, line in _imports(name, path):
            dep = _internal(target)
            theirs = _layer(dep) if dep else None
            if theirs is not None and theirs > mine:
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {dep} ({LAYERS[theirs]} is above {LAYERS[mine]})")
    assert bad == [], "\n".join(bad)


def test_no_import_cycle() -> None:
    graph: dict[str, set[str]] = {}
    for name, path in MODULES.items():
        deps = {_internal(t) for t, _ in _imports(name, path)}
        # a package's __init__ re-exporting its submodules is not a cycle with them
        graph[name] = {d for d in deps if d and d != name and not name.startswith(d + ".")}
    state: dict[str, int] = {}
    stack: list[str] = []
    cycles = []

    def visit(n: str) -> None:
        state[n] = 1
        stack.append(n)
        for d in sorted(graph.get(n, ())):
            if state.get(d) == 1:
                cycles.append(" -> ".join([*stack[stack.index(d):], d]))
            elif d not in state:
                visit(d)
        stack.pop()
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n)
    assert cycles == [], "import cycles:\n" + "\n".join(cycles)


@pytest.mark.parametrize("name", sorted(m for m in MODULES if _layer(m) == 0))
def test_core_is_pure(name: str) -> None:
    path = MODULES[name]
    bad = [f"line {line}: {t}" for t, line in _imports(name, path) if t.split(".")[0] in IMPURE]
    tree = ast.parse(path.read_text())
    calls = [n.lineno for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, "id", "") in ("open", "input", "print")]
    bad += [f"line {line}: open/input/print" for line in calls]
    assert bad == [], f"{name} is in the pure core but does I/O: {bad}"


def test_checks_can_fail(tmp_path: Path) -> None:
    """The walker sees a lazy upward import, a relative one and an impure one."""
    src = tmp_path / "m.py"
    src.write_text("def f():\n    from pointd.runtime import bus\n    import asyncio\nfrom .geometry import rot_z\n")
    found = {t for t, _ in _imports("pointd.core.m", src)}
    assert {"pointd.runtime", "pointd.runtime.bus", "asyncio", "pointd.core.geometry"} <= found
    assert _layer(_internal("pointd.runtime.bus")) > _layer("pointd.core.m")
