"""The package's shape: layers import only downwards, no import cycles, no module over 500 lines.

Layers, lowest first: the leaf modules (errors, files, jsonable, self_command), then
reconstruction -> devices -> sim -> acquisition -> export -> bluesky -> api -> bench -> cli.
A module may import its own layer and the layers below it; ``__main__``
modules are entry points and count as the CLI.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "gonio"
LAYERS = ["errors", "files", "jsonable", "self_command",
          "reconstruction", "devices", "sim", "acquisition", "export", "bluesky", "api", "bench", "cli"]
#: Leaf modules sit side by side at the bottom: none imports another gonio module.
LEAVES = {"errors", "files", "jsonable", "self_command"}
MAX_LINES = 500


def _module_name(path):
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules():
    return {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _imports(name, path):
    """The gonio modules ``name`` imports (at any depth of the file, lazy imports included)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names if alias.name.split(".")[0] == "gonio")
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] != "gonio":
                continue
            modules = _modules()
            for alias in node.names:  # ``from . import store`` names a module
                candidate = f"{target}.{alias.name}"
                found.add(candidate if candidate in modules else target)
    return found


def _layer(module):
    parts = module.split(".")
    if parts[-1] == "__main__":
        return LAYERS.index("cli")  # ``python -m gonio[.sim]``: an entry point, as the CLI is
    if len(parts) == 1:
        return None  # gonio itself (__init__, __main__)
    head = parts[1]
    return LAYERS.index(head) if head in LAYERS else None


def test_every_module_belongs_to_a_layer():
    unknown = [m for m in _modules() if m.count(".") >= 1 and _layer(m) is None]
    assert not unknown, f"modules outside the layers {LAYERS}: {unknown}"


@pytest.mark.parametrize("module", sorted(_modules()))
def test_imports_point_down(module):
    path = _modules()[module]
    mine = _layer(module)
    if mine is None:
        return
    for target in _imports(module, path):
        theirs = _layer(target)
        if theirs is None:
            if target == "gonio":
                continue  # __version__
            pytest.fail(f"{module} imports {target}, which is outside the layers")
        head = module.split(".")[1]
        if head in LEAVES:
            pytest.fail(f"{module} is a leaf module but imports {target}")
        if target.split(".")[1] in LEAVES:
            continue
        assert theirs <= mine, f"{module} ({LAYERS[mine]}) imports {target} ({LAYERS[theirs]}), a layer above it"


def test_no_import_cycle():
    modules = _modules()
    graph = {m: {t for t in _imports(m, p) if t in modules and t != m} for m, p in modules.items()}
    state, stack, cycles = {}, [], []

    def visit(node):
        state[node] = "open"
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == "open":
                cycles.append(stack[stack.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            visit(node)
    real = [c for c in cycles if not any(a.startswith(b + ".") or b.startswith(a + ".") for a, b in zip(c, c[1:]))]
    assert not real, "import cycles: " + "; ".join(" -> ".join(c) for c in real)


@pytest.mark.parametrize("module", sorted(_modules()))
def test_module_is_at_most_500_lines(module):
    lines = len(_modules()[module].read_text().splitlines())
    assert lines <= MAX_LINES, f"{module} has {lines} lines; split it along its seams (at most {MAX_LINES})"
