#!/usr/bin/env python3
"""ECU step time over a full FTP-75 drive (software in the loop, plant in-process).

    python scripts/bench_ecu.py [--strategies BM2 BM13 BM1] [--cycle ftp75] [--repeats 3]

Each ``EnergyManager.step`` call is timed on its own with perf_counter_ns
around the call (the plant, driver and adapter are outside the measurement).
Prints median, p99 and max per strategy (the median of the per-repeat figures)
and the share of the 10 ms period. Target (docs/firmware.md, Speed):
p99 <= 200 µs and median <= 80 µs, i.e. at most 2 % of the period.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from dbc.common.cli import OneLineParser
from firmware_py.core.calibration import load_calibration
from firmware_py.core.energy_manager import EnergyManager
from vehicle_sim.bench.offline.ecu_adapter import EcuController
from vehicle_sim.driving.cycles import get_cycle
from vehicle_sim.loop.runner import run_offline
from vehicle_sim.plant.model import PlantOptions
from vehicle_sim.plant.parameters import load_params


class TimedEnergyManager(EnergyManager):
    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.ns: list[int] = []

    def step(self, inp, now):
        t0 = time.perf_counter_ns()
        out = super().step(inp, now)
        self.ns.append(time.perf_counter_ns() - t0)
        return out


def main() -> None:
    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--strategies", nargs="+", default=["BM2", "BM13", "BM1"])
    ap.add_argument("--cycle", default="ftp75")
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    cal, params, cyc = load_calibration(), load_params(), get_cycle(a.cycle)
    stats: dict[str, list[tuple[float, float, float]]] = {s: [] for s in a.strategies}
    for _ in range(a.repeats):
        for s in a.strategies:  # interleaved, so noise hits every strategy alike
            em = TimedEnergyManager(cal, s)
            run_offline(cyc, lambda plant, em=em: EcuController(em), params, PlantOptions(), record=False)
            us = np.array(em.ns) / 1000.0
            stats[s].append((float(np.median(us)), float(np.percentile(us, 99)), float(us.max())))
    n = len(em.ns)
    print(f"ECU step time over {cyc.name} ({n} steps of 10 ms), {a.repeats} repeats, median of per-repeat figures")
    print(f"{'strategy':9s} {'median us':>10s} {'p99 us':>8s} {'max us':>8s} {'p99 % of 10 ms':>15s}")
    for s, rows in stats.items():
        med = statistics.median(r[0] for r in rows)
        p99 = statistics.median(r[1] for r in rows)
        mx = statistics.median(r[2] for r in rows)
        print(f"{s:9s} {med:10.1f} {p99:8.1f} {mx:8.1f} {p99 / 100:15.2f}")
    print("target: median <= 80 us, p99 <= 200 us")


if __name__ == "__main__":
    main()
