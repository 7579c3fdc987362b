"""``opener``: the command line of the rig, one module per subcommand.

Each command module has ``add_subparser(subparsers)`` and ``_do_<command>(args)``;
the options several share are in ``options``. ``ecu`` and ``sim`` are the two
process programs (``python -m firmware_py``, ``python -m vehicle_sim``) under
their ``opener`` names: they get their arguments untouched.

Every expected failure (bad cycle, bad parameter file, ...) ends in one line
on stderr and a non-zero exit (``firmware_py.shell.run_main``); a traceback means
a bug, and ``opener --debug`` shows one for any error.
"""

from __future__ import annotations

import argparse
import sys

from firmware_py.shell import OneLineParser, add_debug_arg, run_main
from vehicle_sim.commands import (
    analyze,
    cycles,
    ecu,
    export,
    optimize,
    record,
    replay,
    run,
    sim,
    simulate,
    study,
    track,
    train_predictor,
)

# In the order of opener --help.
COMMANDS = (cycles, simulate, run, study, optimize, train_predictor, track, analyze, ecu, sim, replay, record, export)
PROCESSES = {"ecu": ecu.run, "sim": sim.run}


def build_parser() -> argparse.ArgumentParser:
    ap = OneLineParser(prog="opener", description="Energy-manager HIL rehearsal rig (dual-motor EV, thesis Pfeifer 2013)")
    add_debug_arg(ap)
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for command in COMMANDS:
        command.add_subparser(sub)
    for name, p in sub.choices.items():
        # A command's one-line help (opener --help) is also the first line of its own -h.
        if p.description is None:
            p.description = next(a.help for a in sub._choices_actions if a.dest == name)
    return ap


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    lead = 1 if argv[:1] == ["--debug"] else 0
    if len(argv) > lead and argv[lead] in PROCESSES:
        # The process commands take their own full option set: hand it over untouched
        # (opener --debug ecu ... is opener ecu ... --debug).
        return PROCESSES[argv[lead]](argv[lead + 1:] + argv[:lead])
    args = build_parser().parse_args(argv)
    return run_main(f"opener {args.command}", args.func, args, debug=args.debug)
