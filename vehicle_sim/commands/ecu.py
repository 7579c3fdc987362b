"""``opener ecu``: the energy-manager process, the same program as ``python -m firmware_py``.

It takes its own full option set (``--debug`` among them): ``opener`` hands
everything after ``ecu`` to ``run`` untouched, before its own parser sees it.
"""

from __future__ import annotations

import argparse

from firmware_py.__main__ import main as ecu_main


def add_subparser(subparsers) -> None:
    # For opener --help only: the options are the process's own (opener ecu --help).
    p = subparsers.add_parser("ecu", help="the energy-manager process (same as python -m firmware_py)", add_help=False)
    p.add_argument("rest", nargs=argparse.REMAINDER, help="the options of python -m firmware_py (opener ecu --help)")


def run(argv: list[str]) -> int:
    """``opener ecu ARGV``: the process's own parser, error handling and exit status."""
    return ecu_main(argv, prog="opener ecu")
