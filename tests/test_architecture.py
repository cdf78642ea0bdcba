"""The layer rule of hw_docs/architecture.md, checked from the code's own imports (ast, no extra dependency).

Every import in the four packages — at module level or inside a function — is an arrow from one file to another.
An arrow must point down the layer table below (or stay inside its own layer), and the arrows between files must
form no cycle. A failure names the two files.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("radar_hal", "anchor_fw", "calibration", "mifly")

#: layer → (module prefixes that belong to it, layers it may import). Most specific prefix wins.
LAYERS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "hal": (("radar_hal",), ()),
    "anchor": (("anchor_fw",), ("hal",)),
    "core": (("mifly.core", "mifly"), ("hal", "anchor")),
    "sim": (("mifly.sim",), ("core", "hal", "anchor")),
    "recording": (("mifly.flight_recording",), ("core", "hal")),
    "field": (("mifly.field",), ("recording", "sim", "core", "hal", "anchor")),
    "offline": (("mifly.offline",), ("recording", "sim", "core", "hal", "anchor")),
    "calibration": (("calibration",), ("recording", "sim", "core", "hal")),
    "cli": (("mifly.cli",), ("field", "offline", "calibration", "recording", "sim", "core", "hal", "anchor")),
}


def layer_of(module: str, layers=LAYERS) -> str:
    """The layer a dotted module name belongs to (longest matching prefix)."""
    best, best_len = None, -1
    for name, (prefixes, _) in layers.items():
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and len(p) > best_len:
                best, best_len = name, len(p)
    if best is None:
        raise KeyError(module)
    return best


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def project_modules(root: Path) -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            if "firmware" in path.relative_to(root).parts:
                continue  # MicroPython files for the anchor's RP2040: they import each other flat, on the device
            mods[module_name(path, root)] = path
    return mods


def _resolve(target: str, mods: dict[str, Path]) -> str | None:
    """The project module an imported name lives in (``a.b.c`` → ``a.b.c`` or its package ``a.b``)."""
    while target:
        if target in mods:
            return target
        target = target.rpartition(".")[0]
    return None


def imports_of(module: str, path: Path, mods: dict[str, Path]) -> set[str]:
    """Project modules that ``module`` imports anywhere in its file."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    is_pkg = path.name == "__init__.py"
    out: set[str] = set()
    for node in ast.walk(tree):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                pkg = module if is_pkg else module.rpartition(".")[0]
                for _ in range(node.level - 1):
                    pkg = pkg.rpartition(".")[0]
                base = f"{pkg}.{base}" if base else pkg
            names = [f"{base}.{a.name}" for a in node.names]
        for name in names:
            hit = _resolve(name, mods)
            if hit and hit != module:
                out.add(hit)
    return out


def import_graph(root: Path = ROOT) -> dict[str, set[str]]:
    mods = project_modules(root)
    graph = {m: imports_of(m, p, mods) for m, p in mods.items()}
    # a package's __init__ importing its own submodules is how a package re-exports; the reverse edge (a submodule
    # importing its package for a sibling) is what forms a cycle, and is reported.
    return graph


def layer_violations(graph: dict[str, set[str]], layers=LAYERS) -> list[str]:
    bad = []
    for src, targets in sorted(graph.items()):
        ls = layer_of(src, layers)
        allowed = set(layers[ls][1]) | {ls}
        for dst in sorted(targets):
            ld = layer_of(dst, layers)
            if ld not in allowed:
                bad.append(f"{src} ({ls}) imports {dst} ({ld})")
    return bad


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan), each as a sorted list."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in graph:
                continue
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

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def _edges_in(comp: list[str], graph) -> list[str]:
    s = set(comp)
    return [f"{a} -> {b}" for a in comp for b in sorted(graph[a]) if b in s]


def test_every_import_points_down_the_layers():
    bad = layer_violations(import_graph())
    assert not bad, "imports against the layer rule (hw_docs/architecture.md):\n" + "\n".join(bad)


def test_no_import_cycle_between_files():
    graph = import_graph()
    found = cycles(graph)
    assert not found, "import cycles:\n" + "\n".join("; ".join(_edges_in(c, graph)) for c in found)


def test_every_module_has_a_layer():
    for m in import_graph():
        layer_of(m)


def _write(root: Path, rel: str, text: str) -> None:
    p = root / rel
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text, encoding="utf-8")


@pytest.fixture
def toy_tree(tmp_path):
    for pkg in PACKAGES:
        _write(tmp_path, f"{pkg}/__init__.py", "")
    _write(tmp_path, "mifly/core/__init__.py", "")
    _write(tmp_path, "mifly/core/localizer.py", "from radar_hal.frame import RadarFrame\n")
    _write(tmp_path, "radar_hal/frame.py", "import numpy\n")
    _write(tmp_path, "calibration/solve.py", "from mifly.core import localizer\n")
    return tmp_path


def test_rule_holds_on_a_clean_toy_tree(toy_tree):
    g = import_graph(toy_tree)
    assert layer_violations(g) == [] and cycles(g) == []
    assert g["calibration.solve"] == {"mifly.core.localizer"}


def test_an_arrow_against_the_rule_is_named(toy_tree):
    _write(toy_tree, "mifly/core/localizer.py",
           "from radar_hal.frame import RadarFrame\n\ndef f():\n    from calibration.solve import x\n")
    bad = layer_violations(import_graph(toy_tree))
    assert bad == ["mifly.core.localizer (core) imports calibration.solve (calibration)"]


def test_the_driver_may_not_import_the_core(toy_tree):
    _write(toy_tree, "radar_hal/frame.py", "from mifly.core.localizer import Localizer\n")
    bad = layer_violations(import_graph(toy_tree))
    assert "radar_hal.frame (hal) imports mifly.core.localizer (core)" in bad


def test_a_cycle_is_named_with_both_files(toy_tree):
    _write(toy_tree, "mifly/core/dsp.py", "from mifly.core.detection import scan\n")
    _write(toy_tree, "mifly/core/detection.py", "def f():\n    from mifly.core.dsp import power\n")
    g = import_graph(toy_tree)
    assert cycles(g) == [["mifly.core.detection", "mifly.core.dsp"]]
    assert _edges_in(cycles(g)[0], g) == ["mifly.core.detection -> mifly.core.dsp", "mifly.core.dsp -> mifly.core.detection"]


def test_relative_imports_resolve(toy_tree):
    _write(toy_tree, "radar_hal/driver.py", "from .frame import RadarFrame\nfrom . import frame\n")
    g = import_graph(toy_tree)
    assert g["radar_hal.driver"] == {"radar_hal.frame"}
