#!/usr/bin/env python3
"""Wall time of an offline FTP-75 run at the 10 ms step (plant + driver + policy).

    python scripts/bench_plant.py [--repeats 3] [--cycle ftp75]

Prints per-policy median and spread over the repeats, steps per second and
the factor over real time. Target (docs/plant.md, Speed): <= 10 s per FTP-75 run
(>= 250x real time) on the 2-core CI machine. Runs alternate between the
policies so that machine noise hits both alike.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

from dbc.common.cli import OneLineParser
from vehicle_sim.bench.offline.simulate import policy_factory
from vehicle_sim.driving.cycles import get_cycle
from vehicle_sim.loop.runner import run_offline
from vehicle_sim.plant.model import PlantOptions
from vehicle_sim.plant.parameters import load_params


def main() -> None:
    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cycle", default="ftp75")
    ap.add_argument("--no-sync", action="store_true")
    a = ap.parse_args()
    params = load_params()
    cyc = get_cycle(a.cycle)
    opts = PlantOptions(sync=not a.no_sync)
    steps = int(round(cyc.duration_s / 0.01)) + 1
    walls: dict[str, list[float]] = {"fifty": [], "oracle": []}
    for _ in range(a.repeats):
        for pol in walls:
            t0 = time.perf_counter()
            run_offline(cyc, policy_factory(pol), params, opts)
            walls[pol].append(time.perf_counter() - t0)
    print(f"{cyc.name}: {cyc.duration_s:.0f} s of driving, {steps} steps of 10 ms; "
          f"python {platform.python_version()} on {platform.machine()}, {a.repeats} repeats")
    print(f"{'policy':8s} {'median s':>9s} {'min s':>7s} {'max s':>7s} {'steps/s':>9s} {'x real time':>12s} {'us/step':>8s}")
    for pol, w in walls.items():
        med = statistics.median(w)
        print(f"{pol:8s} {med:9.2f} {min(w):7.2f} {max(w):7.2f} {steps / med:9.0f} {cyc.duration_s / med:12.0f} {med / steps * 1e6:8.1f}")
    ratio = statistics.median(walls["oracle"]) / statistics.median(walls["fifty"])
    print(f"oracle / fifty wall-time ratio (same run): {ratio:.2f}")
    print("target: <= 10 s per FTP-75 run, i.e. >= 250x real time")


if __name__ == "__main__":
    main()
