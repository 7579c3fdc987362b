#!/usr/bin/env python3
"""The fault matrix: every fault scenario as a closed-loop run, its reaction measured from the log.

    python scripts/fault_matrix.py                       # the one-process scenarios (python-can virtual bus)
    python scripts/fault_matrix.py -i socketcan -c vcan0 # also those that kill a process (two processes)
    python scripts/fault_matrix.py --only "pedals lost" --json --out docs/fault_matrix.md
    python scripts/fault_matrix.py --only attack --dbc tests/data/opener_e2e_only.dbc  # the attacks before SecOC

Columns: scenario, the reaction seen (mode changes at +ticks after the fault's
start), time to the safe state in 10 ms ticks (ECU: its torque commands at
zero; plant: traction off after its last valid command), frames rejected by
reason, whether the run completed or stopped cleanly, and the checks against
the scenario's expected reaction (vehicle_sim/bench/rig/fault_matrix/scenarios.py). Exits 1
if a check fails. The attacks (scenarios named "attack: ...") compare the rear torque
with an attack-free embedded run of the same cycle, made once (or ``--baseline LOG``).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from dbc import DbcError
from dbc.bus.opening import open_bus
from dbc.bus.options import BusError, add_bus_args, configured, describe
from dbc.codec import load_rig_codec
from dbc.common.cli import OneLineParser
from vehicle_sim.bench.logs.mcap_reader import LogError, read_metadata
from vehicle_sim.bench.rig.fault_matrix.report import format_matrix, outcome_dict
from vehicle_sim.bench.rig.fault_matrix.run import run_scenario
from vehicle_sim.bench.rig.fault_matrix.scenarios import SCENARIOS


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
    ap.add_argument("--dbc", type=Path, metavar="FILE",
                    help="run on this communication matrix (e.g. tests/data/opener_e2e_only.dbc: the attacks before SecOC)")
    ap.add_argument("--baseline", type=Path, metavar="LOG",
                    help="the attack-free log the attacks' rear torque is held against (default: one made here)")
    a = ap.parse_args()
    try:
        if a.dbc is not None:
            load_rig_codec(a.dbc)
        if a.baseline is not None and not read_metadata(a.baseline):
            raise LogError(f"{a.baseline}: not a log of the rig (no 'opener' metadata)")
    except (DbcError, LogError) as exc:
        print(f"fault_matrix: error: {exc}", file=sys.stderr)
        return 2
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
        o = run_scenario(sc, use, work, a.ack_timeout, dbc=a.dbc, baseline=a.baseline)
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
            print("\nnot run (they need two processes: name a bus they share, e.g. -i socketcan -c vcan0): "
                  + "; ".join(skipped))
        print(f"\nlogs: {work}")
    if a.out:
        # As it was run, less where its files went (they do not change the table).
        cmd = " ".join(sys.argv[1:]).replace(f"--out {a.out}", "")
        if a.workdir is not None:
            cmd = cmd.replace(f"--workdir {a.workdir}", "")
        cmd = " ".join(cmd.split())
        a.out.write_text(
            "# Fault matrix\n\n"
            f"Written by `python scripts/fault_matrix.py {cmd}`"
            + (" in a private network namespace" if bus and bus.get("interface") == "udp_multicast" else "")
            + ". Each row is a closed-loop run with the fault injected; times are in 10 ms ticks after the "
            "fault's start (*reaction*: the ECU's mode changes; *normal +n after*: ticks after the fault's end), "
            "*safe state*: ECU torque commands at zero / the plant's traction off after its last valid command; "
            "*rejected*: frames rejected by reason (ECU, and the plant's prefixed); *check*: the scenario's "
            "expected reaction (vehicle_sim/bench/rig/fault_matrix/scenarios.py) held. The rows named *attack:* are a third node "
            "on the bus (vehicle_sim/bench/rig/attacker.py): every frame it injected must be rejected for its reason "
            "(*rejected*: *plant bad_mac* a forged command, *plant stale* a replayed one, *sync bad_mac* a forged "
            "STOP, *plant foreign* a 29-bit, error or FD frame), and the plant's rear torque per tick must stay within "
            "1 Nm of an attack-free run's. Checks named *timing:* judge a real-time run (the 10 ms step kept; no "
            "timeout reaction while a flood loads a node): on a shared 2-core machine a starved node's frames come "
            "late and the other side's timeout supervision reacts as designed, so the tests print these checks rather "
            "than fail on them; what a forged frame can do (a mode change with no timeout, a reason other than a "
            "refusal or a late frame) is always judged. See [robustness.md](robustness.md).\n\n"
            + table + "\n", encoding="utf-8")
    return 0 if all(o.passed for o in outcomes) else 1


if __name__ == "__main__":
    sys.exit(main())
