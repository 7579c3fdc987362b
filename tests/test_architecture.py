"""The layering is a contract: no import cycles, hidden in functions or not (docs/architecture.md)."""

import subprocess
import sys
from typing import ClassVar


def test_no_import_cycle_between_the_projects_modules(root):
    out = subprocess.run([sys.executable, str(root / "scripts" / "check_import_cycles.py")],
                         capture_output=True, text=True, cwd=root)
    assert out.returncode == 0, out.stdout + out.stderr
    assert out.stdout.startswith("no import cycles")


def test_the_cycle_finder_finds_a_cycle_hidden_three_modules_deep(root):
    import importlib.util

    spec = importlib.util.spec_from_file_location("check_import_cycles", root / "scripts" / "check_import_cycles.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)

    class Graph:  # the two calls of grimp's graph that the finder uses
        edges: ClassVar[dict[str, set[str]]] = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
        modules: ClassVar[set[str]] = set(edges)

        def find_modules_directly_imported_by(self, m):
            return self.edges[m]

    assert mod.cycles(Graph()) == [["a", "b", "c"]]


def _picture(root) -> list[list[str]]:
    """The layers of docs/architecture.md's picture of the packages, top to bottom: each a list
    of the packages drawn side by side on one row ("studies | rig" under vehicle_sim.bench)."""
    import re

    text = (root / "docs" / "architecture.md").read_text()
    block = text.split("## The packages and what each may import", 1)[1].split("```", 2)[1]
    rows: list[list[str]] = []
    parent = ""
    for line in block.splitlines():
        m = re.match(r"^ (\S+)\s{2,}", line)            # a package at the left margin
        sub = re.match(r"^   ([a-z0-9_]+(?: \| [a-z0-9_]+)*)\s{2,}", line)   # subpackages under the last one
        if m and not line.startswith("  "):
            parent = m.group(1)
            rows.append([parent])
        elif sub:
            if rows and rows[-1] == [parent]:
                rows.pop()   # the parent is drawn by its rows of subpackages
            rows.append([f"{parent}.{s}" for s in sub.group(1).split(" | ")])
    return rows


def test_the_architecture_picture_names_every_package_and_no_layer_imports_one_drawn_above(root):
    """docs/architecture.md's picture against the import graph: every package and module under
    vehicle_sim (and the bench's sub-packages) is drawn, and no module imports one drawn on a row
    above its own (rows side by side may not import each other either: studies | rig)."""
    import grimp

    rows = _picture(root)
    drawn = [p for row in rows for p in row]
    tail = [d.split(".")[0] for d in drawn if not d.startswith("vehicle_sim")]
    assert tail == sorted(tail, key=["firmware_py", "dbc"].index) and set(tail) == {"firmware_py", "dbc"}, drawn
    for top in ("firmware_py", "dbc"):   # every module or sub-package of theirs is drawn, the matrix's one by one
        for pkg in (root / top).iterdir():
            name = pkg.stem
            if (pkg.is_dir() and (pkg / "__init__.py").exists()) or (pkg.suffix == ".py" and name != "__init__"):
                assert f"{top}.{name}" in drawn, f"{top}.{name}"
    for pkg in (root / "vehicle_sim").iterdir():
        name = pkg.stem
        if (pkg.is_dir() and (pkg / "__init__.py").exists()) or (pkg.suffix == ".py" and name not in ("__init__", "__main__")):
            assert any(d == f"vehicle_sim.{name}" or d.startswith(f"vehicle_sim.{name}.") for d in drawn), name
    for sub in (root / "vehicle_sim" / "bench").iterdir():
        if sub.is_dir() and (sub / "__init__.py").exists():
            assert f"vehicle_sim.bench.{sub.name}" in drawn, sub.name

    graph = grimp.build_graph("dbc", "firmware_py", "vehicle_sim")

    def row_of(module: str) -> int | None:
        best = None
        for i, row in enumerate(rows):
            for p in row:
                if (module == p or module.startswith(p + ".")) and (best is None or len(p) > len(best[1])):
                    best = (i, p)
        return None if best is None else best[0]

    upward = []
    for m in graph.modules:
        i = row_of(m)
        for imp in graph.find_modules_directly_imported_by(m):
            j = row_of(imp)
            if i is not None and j is not None and j < i:
                upward.append(f"{m} (row {i}) imports {imp} (row {j})")
            if i is not None and j == i and rows[i] != [p for p in rows[i] if m.startswith(p)]:
                side = [p for p in rows[i] if m == p or m.startswith(p + ".")]
                other = [p for p in rows[i] if imp == p or imp.startswith(p + ".")]
                if side and other and side != other:
                    upward.append(f"{m} imports {imp}, drawn beside it")
    assert not upward, upward


def test_the_ecus_algorithms_load_without_a_bus_library(root):
    """Every module of firmware_py.core, imported in a fresh interpreter, brings in neither python-can
    nor the ECU's process shell (its runtime, CAN I/O, XCP slave) nor dbc's bus half: the contract
    import-linter checks statically, seen at run time (its one ignored import, dbc.common.pycan's of
    python-can, must stay inside the function that needs it)."""

    mods = sorted(p.stem for p in (root / "firmware_py" / "core").glob("*.py") if p.stem != "__init__")
    assert {"energy_manager", "split", "predictor", "observer", "supervision"} <= set(mods)
    probe = (
        "import importlib, sys\n"
        f"for m in {mods!r}:\n"
        "    importlib.import_module('firmware_py.core.' + m)\n"
        "bad = sorted(n for n in sys.modules if n == 'can' or n.startswith(('can.', 'firmware_py.xcp', "
        "'firmware_py.runtime', 'firmware_py.can_io', 'dbc.bus')))\n"
        "print(' '.join(bad))\n"
    )
    p = subprocess.run([sys.executable, "-c", probe], cwd=root, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.strip() == "", f"firmware_py.core pulls in: {p.stdout.strip()}"
