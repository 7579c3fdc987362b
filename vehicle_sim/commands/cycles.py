"""``opener cycles``: the shipped driving cycles."""

from __future__ import annotations

import argparse

from vehicle_sim.driving.cycles import list_cycles
from vehicle_sim.loop.report import print_json


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser("cycles", help="list the shipped driving cycles")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_do_cycles)


def _do_cycles(args: argparse.Namespace) -> int:
    cycles = list_cycles()
    if args.json:
        print_json([{"name": c.name, "duration_s": c.duration_s, "distance_km": c.distance_km,
                     "max_speed_kmh": c.max_speed_kmh, "stand_in_for": c.stand_in_for or None,
                     "source": c.source} for c in cycles])
        return 0
    print(f"{'cycle':22s} {'duration':>9s} {'distance':>9s} {'v_max':>9s}  notes")
    for c in cycles:
        note = f"stand-in for {c.stand_in_for}, with grade" if c.stand_in_for else c.description
        print(f"{c.name:22s} {c.duration_s:7.0f} s {c.distance_km:6.2f} km {c.max_speed_kmh:5.1f} km/h  {note}")
    return 0
