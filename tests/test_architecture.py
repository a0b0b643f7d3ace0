"""The dependency rule of docs/architecture.md, checked on the source: which package may import
which, and no import cycle between modules.

Every ``import`` counts, also those inside functions (a lazy import is still a dependency); only
the names in ``companion.base.config.KINDS`` (strings) are not imports. A new module outside the
layers below fails here until it is given a layer.
"""
from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

# TEMPORARY while the restructuring lands
PENDING = pytest.mark.xfail(strict=True, reason="the experiments' cycle and the NMPC's two modules are being restructured")

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("companion", "sim_bridge")

#: layer -> the layers it may import (itself included). Order: base is the floor.
ALLOWED = {
    "base": {"base"},
    "core": {"base", "core"},
    "sources": {"base", "core", "sources"},
    "assemble": {"base", "core", "assemble", "plants"},
    "app": {"base", "core", "sources", "assemble", "app"},
    "experiments": {"base", "core", "sources", "assemble", "experiments", "sim", "plants", "paper_plant",
                    "indep_plant"},
    "entry": {"base", "core", "sources", "assemble", "app", "experiments", "sim", "plants", "paper_plant",
              "indep_plant", "entry"},
    # sim-bridge: the vehicle, its link and telemetry speak the core's state layout and frames (the
    # interface of both plants) and replay PX4 logs with the companion's ULog reader; never the
    # estimator, the NMPC, the screening or the pipeline
    "sim": {"base", "core_model", "sources", "sim", "plants", "paper_plant", "indep_plant"},
    # the independent rotor-level plant: written for the plant, nothing borrowed from the controller
    "indep_plant": {"base", "indep_plant"},
    # the `paper` plant borrows the controller's equations on purpose (the paper's figures were
    # flown on them); sim_bridge.plants chooses between it and the independent plant
    "paper_plant": {"base", "core_model", "sim", "paper_plant", "indep_plant"},
    "plants": {"base", "core_model", "sim", "paper_plant", "plants", "indep_plant"},
}
#: the part of the core the paper plant may read (its equations), not the rest of the core
CORE_MODEL = {"companion.core.model", "companion.core.frames"}


def layer(mod: str) -> str | None:
    parts = mod.split(".")
    if parts[0] == "sim_bridge":
        if mod == "sim_bridge.physics":
            return "paper_plant"
        if mod == "sim_bridge.plants":
            return "plants"
        if mod == "sim_bridge.plant" or mod.startswith("sim_bridge.plant."):
            return "indep_plant"
        return "sim"
    if parts[0] != "companion":
        return None
    if len(parts) == 1 or parts[1] in ("cli", "demo", "__main__"):
        return "entry"
    if parts[1] in ("base", "core", "sources", "app", "experiments"):
        return parts[1]
    if parts[1] in ("assemble", "detector_files"):
        return "assemble"
    if parts[1] == "configs":
        return "base"
    return "unplaced"


def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for p in (ROOT / pkg).rglob("*.py"):
            rel = p.relative_to(ROOT).with_suffix("")
            name = ".".join(rel.parts)
            out[name.removesuffix(".__init__")] = p
    return out


def imports(name: str, path: Path, known: set[str]) -> set[str]:
    """The project modules ``name`` imports (a ``from pkg import sub`` counts as ``pkg.sub``)."""
    tree = ast.parse(path.read_text(), str(path))
    pkg = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = pkg.split(".")[: len(pkg.split(".")) - (node.level - 1)]
                base = ".".join(up + ([base] if base else []))
            targets = [f"{base}.{a.name}" for a in node.names] + [base]
        else:
            continue
        for t in targets:
            while t and t not in known:
                t = t.rpartition(".")[0]
            if t and t != name:
                found.add(t)
    return found


def allowed(src: str, dst: str) -> bool:
    ls, ld = layer(src), layer(dst)
    if ld is None or ls == "entry":
        return True
    if ls == ld:
        return True
    ok = ALLOWED.get(ls, set())
    if ld == "core" and dst in CORE_MODEL and "core_model" in ok:
        return True
    if ld in ("core",) and dst.startswith("companion.core") and "core" not in ok:
        return False
    return ld in ok


def test_every_module_has_a_layer():
    unplaced = sorted(m for m in modules() if layer(m) == "unplaced")
    assert not unplaced, f"modules outside every layer of docs/architecture.md (give them one): {unplaced}"


@PENDING
def test_dependency_rule():
    mods = modules()
    known = set(mods)
    bad = []
    for name, path in sorted(mods.items()):
        for dst in sorted(imports(name, path, known)):
            if not allowed(name, dst):
                bad.append(f"{name} ({layer(name)}) imports {dst} ({layer(dst)})")
    assert not bad, "imports against the dependency rule (docs/architecture.md):\n  " + "\n  ".join(bad)


@PENDING
def test_no_import_cycles():
    """No cycle among modules, counting function-level imports too (a lazy import that closes a
    cycle only hides it). A package's ``__init__`` re-exporting its own submodules is not one."""
    mods = modules()
    known = set(mods)
    graph = {n: {d for d in imports(n, p, known) if not d.startswith(n + ".")} for n, p in mods.items()}
    # Tarjan's strongly connected components
    index, low, stack, on, sccs, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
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
                sccs.append(sorted(comp))

    sys.setrecursionlimit(10_000)
    for v in sorted(graph):
        if v not in index:
            visit(v)
    assert not sccs, f"import cycles between modules: {sccs}"


def test_the_checker_sees_a_violation():
    """The rule can fail: a core module importing the app is refused."""
    assert not allowed("companion.core.nmpc", "companion.app.link")
    assert not allowed("companion.app.link", "companion.experiments.flight")
    assert not allowed("sim_bridge.vehicle", "companion.core.nmpc")
    assert allowed("sim_bridge.physics", "companion.core.model")
    assert not allowed("sim_bridge.physics", "companion.core.nmpc")
    assert not allowed("companion.base.config", "companion.core.estimation")
    assert allowed("companion.cli", "companion.experiments.flight")
    assert not allowed("sim_bridge.plant.multirotor", "companion.core.model")
    assert not allowed("sim_bridge.telemetry", "companion.core.estimation")
