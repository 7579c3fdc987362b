"""Import cycles between the project's modules, at module level or inside functions.

    python scripts/check_import_cycles.py      # exit 1 and the cycles, or "no import cycles"

grimp (import-linter's graph library) sees every import statement, including
those inside functions, so a cycle hidden behind a deferred import is still a
cycle here. A package's ``__init__`` is not counted as importing its children.
"""

from __future__ import annotations

import argparse
import sys

import grimp

from dbc.common.cli import OneLineParser

PACKAGES = ("dbc", "firmware_py", "vehicle_sim")


def cycles(graph) -> list[list[str]]:
    mods = sorted(graph.modules)
    edges = {m: sorted(graph.find_modules_directly_imported_by(m)) for m in mods}
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def strong(v):  # Tarjan, iterative enough for a few hundred modules
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                strong(w)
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
            if len(comp) > 1 or v in edges.get(v, ()):
                out.append(sorted(comp))

    sys.setrecursionlimit(10000)
    for m in mods:
        if m not in index:
            strong(m)
    return out


def main() -> int:
    OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter).parse_args()
    graph = grimp.build_graph(*PACKAGES, include_external_packages=False)
    found = cycles(graph)
    for comp in found:
        print("import cycle among: " + ", ".join(comp))
        for m in comp:
            for w in sorted(graph.find_modules_directly_imported_by(m)):
                if w in comp:
                    d = graph.get_import_details(importer=m, imported=w)
                    where = ", ".join(f"line {x['line_number']}" for x in d)
                    print(f"    {m} -> {w} ({where})")
    if not found:
        print(f"no import cycles among the modules of {', '.join(PACKAGES)}")
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
