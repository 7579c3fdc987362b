#!/usr/bin/env python3
"""The attack bench's attacks before and after SecOC: each attack alone, on the E2E-only matrix and on the authenticated one.

    python scripts/attack_figures.py [--out FILE.md] [--workdir DIR] [--json]

Each attack runs for 10 s (15 to 25 s) in a 35 s NEDC run, embedded and in lock-step (the fault
matrix's "attack:" scenarios, vehicle_sim/bench/rig/fault_matrix/scenarios.py), once on
tests/data/opener_e2e_only.dbc (the matrix as the attacker found it: CRC and alive counter only)
and once on dbc/opener.dbc; a forged STOP also as the single frame that ended a run. Every figure is
read from the run's log: the frames the attacker injected, what the receiving node rejected by
reason (on the E2E-only matrix these are mostly the *real* frames, dropped behind forged ones that
were taken), and the most the plant's rear torque in the window differed from an attack-free run's
(one per matrix). About 2 minutes on two cores.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
from pathlib import Path

from dbc.common.cli import OneLineParser
from vehicle_sim.bench.rig.fault_matrix.judge import receiver, run_codec
from vehicle_sim.bench.rig.fault_matrix.run import baseline_run, run_scenario
from vehicle_sim.bench.rig.fault_matrix.scenarios import SCENARIOS, scenario

E2E_ONLY = Path(__file__).resolve().parents[1] / "tests" / "data" / "opener_e2e_only.dbc"
MATRICES = (("E2E only", E2E_ONLY), ("SecOC", None))


def _cases():
    for sc in SCENARIOS:
        if sc.attacks and not sc.processes:
            yield sc
            if sc.name.startswith("attack: forged STOP"):
                yield dataclasses.replace(sc, name="attack: one forged STOP", faults=("forge-stop@20",))


def _row(o, matrix: str) -> dict:
    codec = run_codec(o.dbc)
    injected = sum(int(a.get("injected") or 0) for a in o.attack.get("attacks", []))
    rej: dict[str, int] = {}
    for a in o.attack.get("attacks", []):
        node = receiver(codec, a["message"])
        if a.get("frame", "classic") != "classic":
            rej[f"{node} foreign"] = o.node_rejected.get(f"{node}_foreign", 0)
            continue
        for why, n in ((o.node_rejected.get(node) or {}).get(a["message"]) or {}).items():
            rej[f"{node} {a['message']} {why}"] = n
    return {"attack": o.scenario.name.removeprefix("attack: "), "faults": list(o.scenario.faults), "matrix": matrix,
            "injected": injected, "rejected": rej, "torque_deviation_nm": o.torque_deviation_nm,
            "completed": o.completed, "stop_reason": o.stop_reason, "worst_mode": o.worst_mode, "passed": o.passed,
            "log": o.log}


def _table(rows: list[dict]) -> str:
    out = ["| attack | matrix | injected | rejected by the receiver (reason) | rear torque vs attack-free, max | run |",
           "|---|---|---|---|---|---|"]
    for r in rows:
        rej = ", ".join(f"{k} {v}" for k, v in sorted(r["rejected"].items())) or "none"
        dev = "-" if r["torque_deviation_nm"] is None else f"{r['torque_deviation_nm']:.2f} Nm"
        run = "completed" if r["completed"] else f"stopped: {r['stop_reason'].split(':')[0]}"
        out.append(f"| {r['attack']} | {r['matrix']} | {r['injected']} | {rej} | {dev} | {run} |")
    return "\n".join(out)


def main() -> int:
    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workdir", type=Path, help="keep the runs' MCAP logs here")
    ap.add_argument("--out", type=Path, help="also write the table as Markdown")
    ap.add_argument("--json", action="store_true", help="print the rows as JSON")
    a = ap.parse_args()
    work = a.workdir or Path(tempfile.mkdtemp(prefix="opener-attacks-"))
    work.mkdir(parents=True, exist_ok=True)
    rows = []
    for sc in _cases():
        for matrix, dbc in MATRICES:
            where = work / matrix.replace(" ", "_")
            where.mkdir(exist_ok=True)
            # One attack-free run per matrix: the E2E-only one rounds ESP's friction force to 10 N, not 160.
            base = baseline_run(scenario("attack: torque commands spoofed 10 s"), where, dbc)
            o = run_scenario(sc, None, where, 0.5, dbc=dbc, baseline=base)
            rows.append(_row(o, matrix))
            print(f"  {sc.name} on {matrix}: {rows[-1]['injected']} injected, "
                  f"{o.torque_deviation_nm} Nm ({o.wall_s:.1f} s)", file=sys.stderr, flush=True)
    if a.json:
        print(json.dumps(rows, indent=1))
    else:
        print(_table(rows))
    if a.out:
        a.out.write_text(_table(rows) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
