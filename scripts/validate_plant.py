#!/usr/bin/env python3
"""Validate the plant against the thesis: ΔSOC, improvement, energy balance,
top speed, 0-100 km/h, and the plots of fig. 2.5, C.1 and 3.1.

    python scripts/validate_plant.py [--params FILE] [--out docs/figures] [--no-plots]

Exits non-zero when a bound of the plant validation (docs/plant.md) does not hold.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from dbc.common.cli import OneLineParser
from vehicle_sim.bench.offline import performance, plots
from vehicle_sim.bench.offline.validation import (
    HELD_OUT_CYCLES,
    THESIS_IMPROVEMENT,
    check,
    format_tables,
    orderings,
    read_study,
    single_motor,
    validate_cycles,
)
from vehicle_sim.plant.model import PlantOptions
from vehicle_sim.plant.parameters import load_params

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--params", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "figures")
    ap.add_argument("--no-plots", action="store_true")
    ap.add_argument("--jobs", type=int, default=None)
    a = ap.parse_args()
    params = load_params(a.params)
    t0 = time.perf_counter()
    results = validate_cycles(str(a.params) if a.params else None, jobs=a.jobs)
    print(f"plant {params.meta.name} {params.meta.version} ({params.source}, sha256 {params.digest})\n")
    print(format_tables(results))
    vmax = performance.top_speed_kmh(params)
    t100 = performance.acceleration_time_s(params)
    print("")
    print(f"Top speed {vmax:.1f} km/h (thesis 140 km/h, bound 135-145); 0-100 km/h {t100:.1f} s; "
          f"80-120 km/h {performance.acceleration_time_s(params, 80, 120):.1f} s")
    physical = validate_cycles(str(a.params) if a.params else None, jobs=a.jobs, options=PlantOptions())
    print("\nPhysical set-up (clutch synchronisation on, thermal plant from the parameter file's 25 °C):")
    print(f"  {'cycle':20s} {'50:50 ΔSOC %':>13s} {'oracle ΔSOC %':>14s} {'improvement %':>14s} {'#sw':>5s} {'syncs':>6s} {'sync Wh':>8s}")
    for r in physical:
        o = r.metrics["oracle"]
        print(f"  {r.cycle:20s} {r.metrics['fifty']['dsoc_pct']:13.3f} {o['dsoc_pct']:14.3f} {r.improvement_pct:14.2f} "
              f"{o['switches']:5d} {o['syncs']:6d} {o['sync_kwh'] * 1000:8.1f}")
    print("\nHeld out (what the calibration fit never saw; the orderings from docs/study/results.csv):")
    by = {r.cycle: r for r in results}
    for c in HELD_OUT_CYCLES:
        if c in by:
            print(f"  optimal split's gain on {c:20s} {by[c].improvement_pct:6.2f} %  (thesis {THESIS_IMPROVEMENT[c]:.2f} %)")
    study = ROOT / "docs" / "study" / "results.csv"
    if study.exists():
        rows = read_study(study)
        tau, one = orderings(rows), single_motor(rows)
        print(f"  {'cycle':20s} {'τ ΔSOC_imp':>10s} {'τ #switches':>11s} {'BM3 ours':>9s} {'thesis':>7s} {'BM4 ours':>9s} {'thesis':>7s}")
        for c, t in tau.items():
            (o3, t3), (o4, t4) = one[c]["BM3"], one[c]["BM4"]
            print(f"  {c:20s} {t['dsoc_imp_pct']:10.3f} {t['switches']:11.3f} {o3:9.2f} {t3:7.2f} {o4:9.2f} {t4:7.2f}")
    bad = check(results) + [f"physical set-up: {b}" for b in check(physical, improvement=False)]
    if not 135.0 <= vmax <= 145.0:
        bad.append(f"top speed {vmax:.1f} km/h outside 140 ± 5 km/h")
    if not a.no_plots:
        a.out.mkdir(parents=True, exist_ok=True)
        for p in (plots.efficiency_map(params, a.out / "fig2_5_efficiency_map.png"),
                  plots.cycle_traces(a.out / "figC_1_cycles.png"),
                  plots.oracle_split_map(params, a.out / "fig3_1_oracle_split.png")):
            print(f"wrote {p}")
    print(f"\n{(len(results) + len(physical)) * 2} runs in {time.perf_counter() - t0:.0f} s")
    if bad:
        print("\nBOUNDS NOT MET:")
        for b in bad:
            print(f"  - {b}")
        return 1
    print("all bounds of the plant validation hold")
    return 0


if __name__ == "__main__":
    sys.exit(main())
