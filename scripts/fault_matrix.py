#!/usr/bin/env python3
"""The fault matrix: every fault scenario as a closed-loop run, its reaction measured from the log.

    python scripts/fault_matrix.py                       # the one-process scenarios (python-can virtual bus)
    python scripts/fault_matrix.py -i socketcan -c vcan0 # also those that kill a process (two processes)
    python scripts/fault_matrix.py --only "pedals lost" --json --out docs/fault_matrix.md

Columns: scenario, the reaction seen (mode changes at +ticks after the fault's
start), time to the safe state in 10 ms ticks (ECU: its torque commands at
zero; plant: traction off after its last valid command), frames rejected by
reason, whether the run completed or stopped cleanly, and the checks against
the scenario's expected reaction (vehicle_sim/bench/rig/fault_matrix.py). Exits 1
if a check fails.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from dbc.bus import BusError, add_bus_args, configured, describe, open_bus
from firmware_py.shell import OneLineParser
from vehicle_sim.bench.rig.fault_matrix import SCENARIOS, format_matrix, outcome_dict, run_scenario


def main() -> int:
    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_bus_args(ap)
    ap.add_argument("--only", action="append", metavar="TEXT", help="scenarios whose name contains TEXT")
    ap.add_argument("--all-two-process", action="store_true",
                    help="with a bus: run every scenario as two processes on it, not only the kills")
    ap.add_argument("--workdir", type=Path, help="keep the runs' MCAP logs here")
    ap.add_argument("--json", action="store_true", help="print the outcomes as JSON")
    ap.add_argument("--out", type=Path, help="also write the table as Markdown")
    ap.add_argument("--ack-timeout", type=float, default=2.0)
    a = ap.parse_args()
    try:
        bus = configured(a)
        if bus is not None:
            open_bus(bus).shutdown()
    except BusError as exc:
        print(f"fault_matrix: error: {exc}", file=sys.stderr)
        return 2
    work = a.workdir or Path(tempfile.mkdtemp(prefix="opener-faults-"))
    work.mkdir(parents=True, exist_ok=True)
    chosen = [s for s in SCENARIOS if not a.only or any(t.lower() in s.name.lower() for t in a.only)]
    if not chosen:
        print(f"fault_matrix: error: no scenario matches {a.only}", file=sys.stderr)
        return 2
    outcomes, skipped = [], []
    for sc in chosen:
        if sc.processes and bus is None:
            skipped.append(sc.name)
            continue
        use = bus if (sc.processes or a.all_two_process) else None
        o = run_scenario(sc, use, work, a.ack_timeout)
        outcomes.append(o)
        if not a.json:
            print(f"  {sc.name}: {'ok' if o.passed else 'FAIL'} ({o.wall_s:.1f} s, {describe(use) if use else 'embedded'})",
                  file=sys.stderr, flush=True)
    table = format_matrix(outcomes)
    if a.json:
        print(json.dumps([outcome_dict(o) for o in outcomes], indent=1))
    else:
        print(table)
        if skipped:
            print("\nnot run (they kill a process: name a bus shared by two processes, e.g. -i socketcan -c vcan0): "
                  + "; ".join(skipped))
        print(f"\nlogs: {work}")
    if a.out:
        cmd = " ".join(sys.argv[1:]).replace(f"--out {a.out}", "").strip()
        a.out.write_text(
            "# Fault matrix\n\n"
            f"Written by `python scripts/fault_matrix.py {cmd}`"
            + (" in a private network namespace" if bus and bus.get("interface") == "udp_multicast" else "")
            + ". Each row is a closed-loop run with the fault injected; times are in 10 ms ticks after the "
            "fault's start (*reaction*: the ECU's mode changes; *normal +n after*: ticks after the fault's end), "
            "*safe state*: ECU torque commands at zero / the plant's traction off after its last valid command; "
            "*rejected*: frames rejected by reason (ECU, and the plant's prefixed); *check*: the scenario's "
            "expected reaction (vehicle_sim/bench/rig/fault_matrix.py) held. See [robustness.md](robustness.md).\n\n"
            + table + "\n", encoding="utf-8")
    return 0 if all(o.passed for o in outcomes) else 1


if __name__ == "__main__":
    sys.exit(main())
