"""``opener sim``: the vehicle-simulator process, the same program as ``python -m vehicle_sim``.

It takes its own full option set (``--debug`` among them): ``opener`` hands
everything after ``sim`` to ``run`` untouched, before its own parser sees it.
"""

from __future__ import annotations

import argparse

from vehicle_sim.node.main import main as sim_main


def add_subparser(subparsers) -> None:
    # For opener --help only: the options are the process's own (opener sim --help).
    p = subparsers.add_parser("sim", help="the vehicle-simulator process (same as python -m vehicle_sim)", add_help=False)
    p.add_argument("rest", nargs=argparse.REMAINDER, help="the options of python -m vehicle_sim (opener sim --help)")


def run(argv: list[str]) -> int:
    """``opener sim ARGV``: the process's own parser, error handling and exit status."""
    return sim_main(argv, prog="opener sim")
