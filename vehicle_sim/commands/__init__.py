"""``opener``: the command line of the rig, one module per subcommand.

Each command module has ``add_subparser(subparsers)`` and ``_do_<command>(args)``;
the options several share are in ``options``. ``ecu`` and ``sim`` are the two
process programs (``python -m firmware_py``, ``python -m vehicle_sim``) under
their ``opener`` names: they get their arguments untouched.

Every expected failure (bad cycle, bad parameter file, ...) ends in one line
on stderr and a non-zero exit (``dbc.common.cli.run_main``); a traceback means
a bug, and ``opener --debug`` shows one for any error.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from types import ModuleType

from dbc.common.cli import OneLineParser, add_debug_arg, run_main

# The command modules, in the order of opener --help; a command's name is its module's with
# "-" for "_". A command imports only its own module: every module at each start cost a run
# of `opener simulate` 2.6 s of imports it did not use (analyze's MCAP reader, the rig, tqdm).
COMMAND_MODULES = ("cycles", "simulate", "run", "study", "optimize", "train_predictor", "track", "analyze",
                   "ecu", "sim", "replay", "record", "export", "a2l", "keys")
PROCESS_MODULES = ("ecu", "sim")  # the two process programs: they take their arguments untouched
PLOTTING = ("study", "optimize", "train-predictor", "analyze", "track")  # commands that may draw figures


def command_module(name: str) -> ModuleType:
    """The module of the command ``name`` ("train-predictor" or "train_predictor")."""
    return importlib.import_module(f"vehicle_sim.commands.{name.replace('-', '_')}")


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """opener's parser with every command, or with the command ``only`` alone (its own run)."""
    ap = OneLineParser(prog="opener", description="Energy-manager HIL rehearsal rig (dual-motor EV, thesis Pfeifer 2013)")
    add_debug_arg(ap)
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        if only is None or name == only:
            command_module(name).add_subparser(sub)
    for name, p in sub.choices.items():
        # A command's one-line help (opener --help) is also the first line of its own -h.
        if p.description is None:
            p.description = next(a.help for a in sub._choices_actions if a.dest == name)
    return ap


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    lead = 1 if argv[:1] == ["--debug"] else 0
    name = argv[lead].replace("-", "_") if len(argv) > lead else ""
    if name in PROCESS_MODULES and argv[lead] == name:
        # The process commands take their own full option set: hand it over untouched
        # (opener --debug ecu ... is opener ecu ... --debug).
        return command_module(name).run(argv[lead + 1:] + argv[:lead])
    # A known command's name (not an option, not a typo): parse with its parser alone.
    only = name if name in COMMAND_MODULES and argv[lead] == name.replace("_", "-") else None
    args = build_parser(only).parse_args(argv)
    if args.command in PLOTTING:
        from vehicle_sim.bench.offline.plotstyle import matplotlib_dirs_usable

        matplotlib_dirs_usable(lambda line: print(f"opener {args.command}: {line}", file=sys.stderr))
    return run_main(f"opener {args.command}", args.func, args, debug=args.debug)
