"""The architecture, as data, and a test that holds the code to it.

Every module of the ``space`` package belongs to one layer; a layer may import only from the
layers before it (and from its own, without cycles). Read the table top to bottom to see where
a new line of code belongs:

- **core**: pure models and formats — geometry, radiometry, the response, off-axis falloff, frame
  folders, the room config, messages and keys, calibration files, errors; the simulator's named
  parameter sets (which the room config validates against). numpy in, numpy out; no I/O but
  reading and writing their own file formats.
- **steps**: per-frame and per-observation computation built on the core — spot measurement, the
  camera step, the fusion step and engine (``space.fusion``), the simulator (``space.sim``).
- **io**: everything that touches the outside — Zenoh (``space.transport``, the only module that
  imports ``zenoh``), frame sources and cameras, Rerun (``space.viz``, the only package that
  imports ``rerun``), the client library, the simulated clock, scheduling, process running.
- **calibration**: the calibration procedures (``space.calibration``, folder ``calibration/``).
- **nodes**: the processes (``space.nodes``, folder ``nodes/``): small ``main()``s wiring a
  source, a step and a transport.
- **apps**: what a user runs (``space.apps``): the ``space`` command, the demo, the benches,
  replay, watch. Nothing imports an application.
"""

from __future__ import annotations

import ast
import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Module-name prefixes of each layer, lowest first; the longest matching prefix decides.
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    (
        "core",
        (
            "space",
            "space.errors",
            "space.geometry",
            "space.radiometry",
            "space.response",
            "space.offaxis",
            "space.frames",
            "space.config",
            "space.messages",
            "space.calibfile",
            "space.credentials",
            "space.acl",
            "space.validate",
            "space.rosmsg",
            "space.roswire",
            "space.sim.profiles",
            "space.sim.alt_profiles",
        ),
    ),
    (
        "steps",
        (
            "space.spots",
            "space.bracket",
            "space.camera_step",
            "space.frame_noise",
            "space.frame_step",
            "space.measure",
            "space.preview",
            "space.fusion",
            "space.sim",
        ),
    ),
    (
        "io",
        (
            "space.transport",
            "space.security",
            "space.sources",
            "space.viz",
            "space.client",
            "space.simclock",
            "space.realtime",
            "space.runtime",
            "space.processes",
            "space.rosenv",
        ),
    ),
    ("calibration", ("space.calibration",)),
    ("nodes", ("space.nodes",)),
    ("apps", ("space.apps",)),
)

# Third-party packages that only one place may import.
ONLY_IN = {"zenoh": ("space.transport",), "rerun": ("space.viz",)}

# Where each package's folder is in the repository (setuptools' package-dir).
FOLDERS = {
    "space": ROOT / "space",
    "space.nodes": ROOT / "nodes",
    "space.calibration": ROOT / "calibration",
}


def _modules() -> dict[str, Path]:
    out: dict[str, Path] = {}
    for package, folder in FOLDERS.items():
        for path in sorted(folder.rglob("*.py")):
            parts = path.relative_to(folder).with_suffix("").parts
            name = ".".join((package, *parts))
            if name.endswith(".__init__"):
                name = name[: -len(".__init__")]
            if name.startswith("space.nodes.") and package == "space":
                continue
            out[name] = path
    # A folder mapped elsewhere is not part of space/'s own tree.
    return {n: p for n, p in out.items() if not _shadowed(n, p)}


def _shadowed(name: str, path: Path) -> bool:
    return any(
        name.startswith(pkg + ".") or name == pkg
        for pkg, folder in FOLDERS.items()
        if pkg != "space" and not path.is_relative_to(folder)
    )


MODULES = _modules()


def layer_of(module: str) -> int:
    """Index in :data:`LAYERS` of ``module``'s layer (longest matching prefix)."""
    best, best_len = -1, -1
    for index, (_, prefixes) in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best_len:
                best, best_len = index, len(prefix)
    return best


def _resolve(module: str, name: str | None, level: int, is_package: bool) -> list[str]:
    if level:
        base = module.split(".")
        if not is_package:
            base = base[:-1]
        base = base[: len(base) - (level - 1)]
        target = ".".join([*base, name] if name else base)
    else:
        target = name or ""
    return [target]


def imports_of(module: str, path: Path) -> list[tuple[str, int]]:
    """(imported name, line) for every import in ``module``'s source, at any depth (a lazy
    import inside a function is a dependency too)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            (target,) = _resolve(module, node.module, node.level, path.name == "__init__.py")
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                out.append((sub if sub in MODULES else target, node.lineno))
    return out


def _internal(name: str) -> str | None:
    """The project module ``name`` refers to (itself, or its package), or None if external."""
    while name:
        if name in MODULES:
            return name
        name = name.rpartition(".")[0]
    return None


def _graph() -> dict[str, dict[str, int]]:
    graph: dict[str, dict[str, int]] = {}
    for module, path in MODULES.items():
        edges: dict[str, int] = {}
        for name, line in imports_of(module, path):
            target = _internal(name)
            if target and target != module and not module.startswith(target + "."):
                edges.setdefault(target, line)
        graph[module] = edges
    return graph


def test_the_table_covers_every_module():
    assert len(MODULES) > 80, "the package's modules were not found"
    unplaced = [m for m in MODULES if layer_of(m) < 0]
    assert not unplaced, f"modules in no layer: {unplaced}"
    assert "space.nodes.camera" in MODULES and "space.calibration.room" in MODULES


def test_no_layer_reaches_up():
    graph = _graph()
    assert sum(len(e) for e in graph.values()) > 200, "no imports were read"
    wrong = []
    for module, edges in graph.items():
        for target, line in edges.items():
            if layer_of(target) > layer_of(module):
                wrong.append(
                    f"{MODULES[module].relative_to(ROOT)}:{line}: {module} "
                    f"({LAYERS[layer_of(module)][0]}) imports {target} "
                    f"({LAYERS[layer_of(target)][0]})"
                )
    assert not wrong, "imports that reach up a layer:\n" + "\n".join(wrong)


def test_no_two_modules_import_each_other():
    graph = _graph()
    cycles = []
    # Tarjan's strongly connected components: any with two or more modules is a cycle.
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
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
                cycles.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    assert not cycles, "modules that import each other (directly or round a circle): " + "; ".join(
        " <-> ".join(c) for c in cycles
    )


@pytest.mark.parametrize("package", sorted(ONLY_IN))
def test_one_module_touches_each_outside_system(package):
    allowed = ONLY_IN[package]
    wrong = [
        f"{module} (line {line})"
        for module, path in MODULES.items()
        for name, line in imports_of(module, path)
        if name.split(".")[0] == package
        and not any(module == a or module.startswith(a + ".") for a in allowed)
    ]
    assert importlib.util.find_spec(package) is not None
    assert not wrong, f"{package} imported outside {allowed}: {wrong}"


def test_a_swapped_layer_fails():
    """Convention test: the check sees an upward import when one is there."""
    assert layer_of("space.apps.cli") > layer_of("space.nodes.camera") > layer_of("space.geometry")
    assert layer_of("space.sim.profiles") == 0 and layer_of("space.sim.camera") == 1
