"""The layering is a contract: no import cycles, hidden in functions or not (docs/architecture.md)."""

import subprocess
import sys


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
        edges = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
        modules = set(edges)

        def find_modules_directly_imported_by(self, m):
            return self.edges[m]

    assert mod.cycles(Graph()) == [["a", "b", "c"]]
