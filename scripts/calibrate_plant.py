#!/usr/bin/env python3
"""The plant's calibration fit, reproducibly (vehicle_sim/bench/offline/plant_fit.py has
the free parameters, their bounds and why, the four thesis targets and the optimiser).

    python scripts/calibrate_plant.py [--params FILE]              # residuals of a file
    python scripts/calibrate_plant.py --fit [--write OUT.toml]     # run the fit from its start
    python scripts/calibrate_plant.py ... --docs docs/plant.md     # write the record there

Without ``--fit`` it runs the four target runs on the parameter file (the shipped one by
default) and prints their residuals. With ``--fit`` it runs the least-squares fit from the
generic starting values (about 30-60 full offline runs: 10-20 min on two cores) and
prints the optimum beside the file's values; ``--write`` writes a parameter file with the
optimum in place of the file's values (every comment kept; an existing file is never
overwritten). ``--docs`` replaces the calibration record in docs/plant.md (between its
``calibrate_plant`` markers) with what this run measured.

Exits 1 when ``--fit`` lands on values other than the file's (the shipped file is then not
the fit's result), 2 on bad input.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from dbc.common.cli import OneLineParser
from vehicle_sim.bench.offline import plant_fit
from vehicle_sim.plant.parameters import DEFAULT_PARAMS, ParameterError, load_params

ROOT = Path(__file__).resolve().parents[1]
BEGIN, END = "<!-- calibrate_plant: begin -->", "<!-- calibrate_plant: end -->"


def record(params_path: Path, got, fitted=None, evaluations=None, status="") -> str:
    shipped = plant_fit.shipped_values(params_path)
    lines = [BEGIN, "",
             f"Written by `python scripts/calibrate_plant.py{' --fit' if fitted else ''} --docs docs/plant.md` "
             f"on `{params_path.relative_to(ROOT) if params_path.is_relative_to(ROOT) else params_path}`.", "",
             "| free parameter | start | bounds | " + ("fit | " if fitted else "") + "file | why these bounds |",
             "|---|---|---|" + ("---|" if fitted else "") + "---|---|"]
    for f in plant_fit.FREE:
        fit_col = f"{fitted[f.name]:.6g} | " if fitted else ""
        lines.append(f"| `{f.name}` | {f.start:.6g} | {f.lower:.6g} - {f.upper:.6g} | {fit_col}"
                     f"{shipped[f.name]:.6g} | {f.why} |")
    lines += ["", "Residuals of the file's values (thesis set-up: motor temperatures held at 60 °C, ideal clutch):", "",
              plant_fit.residual_table(got)]
    if fitted:
        lines += ["", f"The fit: {evaluations} evaluations of the four runs; {status}"]
    lines += ["", END]
    return "\n".join(lines)


def write_docs(doc: Path, block: str) -> None:
    text = doc.read_text(encoding="utf-8")
    if text.count(BEGIN) != 1 or text.count(END) != 1:
        sys.exit(f"calibrate_plant: {doc}: expected one '{BEGIN}' and one '{END}' marker")
    head, rest = text.split(BEGIN)
    _, tail = rest.split(END)
    doc.write_text(head + block + tail, encoding="utf-8")


def main() -> int:
    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--params", type=Path, default=DEFAULT_PARAMS, help="parameter file (default: the shipped one)")
    ap.add_argument("--fit", action="store_true", help="run the fit from its starting values")
    ap.add_argument("--write", type=Path, metavar="OUT", help="with --fit: write the fitted parameter file here")
    ap.add_argument("--docs", type=Path, metavar="MD", help="replace the calibration record in this Markdown file")
    ap.add_argument("--jobs", type=int, default=None)
    a = ap.parse_args()
    if a.write and not a.fit:
        ap.error("--write needs --fit")
    if a.write and a.write.exists():
        ap.error(f"{a.write}: exists; give a new path (a parameter file is never overwritten)")
    try:
        load_params(a.params)
    except ParameterError as exc:
        ap.error(str(exc))
    t0 = time.perf_counter()
    fitted = None
    if a.fit:
        print(f"fitting {', '.join(f.name for f in plant_fit.FREE)} to ΔSOC of "
              + ", ".join(f"{c}/{p}" for c, p in plant_fit.TARGETS), flush=True)
        res = plant_fit.fit(a.params, jobs=a.jobs, log=lambda s: print(s, flush=True))
        fitted = res.values
        print(f"\n{res.status} after {res.evaluations} evaluations; optimum (rounded as written):")
        print(plant_fit.residual_table(res.dsoc))
    got = plant_fit.dsoc(plant_fit.shipped_values(a.params), a.params, jobs=a.jobs or 2)
    print(f"\nresiduals of {a.params}:")
    print(plant_fit.residual_table(got))
    differ = []
    if fitted:
        shipped = plant_fit.shipped_values(a.params)
        print(f"\n  {'parameter':36s} {'fit':>12s} {'file':>12s}")
        for f in plant_fit.FREE:
            print(f"  {f.name:36s} {fitted[f.name]:12.6g} {shipped[f.name]:12.6g}")
            if fitted[f.name] != shipped[f.name]:
                differ.append(f.name)
        if a.write:
            plant_fit.write_params(fitted, a.write, a.params)
            print(f"wrote {a.write}")
    if a.docs:
        write_docs(a.docs, record(a.params.resolve(), got, fitted, res.evaluations if fitted else None,
                                  res.status if fitted else ""))
        print(f"wrote the calibration record to {a.docs}")
    print(f"\n{time.perf_counter() - t0:.0f} s")
    if differ:
        print(f"the file is not the fit's result: {', '.join(differ)} differ")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
