"""``opener export``: a log's CAN frames for CANalyzer/CANoe, can-utils, PCAN-View or asammdf/INCA."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dbc.common.errors import EXIT_FAILED, EXIT_OK, OpenerError
from vehicle_sim.bench.logs import export
from vehicle_sim.commands import progress
from vehicle_sim.commands.options import SignalStop


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser(
        "export", help="write a log's CAN frames as .asc/.blf (CANalyzer/CANoe), .log (candump), .trc (PCAN-View), "
                       ".csv or .mf4 (asammdf, INCA)",
        description="Write the CAN frames of an MCAP log (/can/raw) in the format of OUT's suffix: "
                    ".asc, .blf (Vector CANalyzer/CANoe), .log (candump/can-utils), .trc (PEAK PCAN-View), "
                    f".csv (python-can), .mf4 (ASAM MDF 4: asammdf, INCA, MDA; needs {export.MF4_INSTALL}).")
    p.add_argument("log", type=Path, metavar="LOG", help="the MCAP log")
    p.add_argument("out", type=Path, metavar="OUT", help=f"the file to write; its suffix picks the format ({export.supported()})")
    p.add_argument("--time", choices=export.TIME_BASES, default="log",
                   help="timestamps: log (default) = the log time, on a lock-step log the simulated time (the run's "
                        "start + tick x 10 ms, the frames of a tick at one time), on a real-time log the bus receive "
                        "time; receive = the wall-clock time the recorder received each frame (a lock-step log's "
                        "publish_time: how fast the recording ran)")
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    progress.add_progress_arg(p)
    p.set_defaults(func=_do_export)


def _do_export(args: argparse.Namespace) -> int:
    try:
        return _export(args)
    except OpenerError as exc:
        # the last guard of the one-line error: a message made elsewhere with a name in it
        exc.args = (export.one_line(str(exc)),)
        raise


def _export(args: argparse.Namespace) -> int:
    # The cheap refusals first, before the log is read: an unusable OUT is bad input (2);
    # a log that cannot be read (LogError) is bad input too, through the top-level handler.
    export.check_format(args.out)
    export.check_out(args.out, args.log)
    export.refuse_existing(args.out, args.overwrite)
    label = f"export {export.shown(args.log.name)}"
    with SignalStop() as sig, progress.bar(args, label, None, "of the log") as bar:
        res = export.export_log(args.log, args.out, args.time, args.overwrite, sig.event, on_progress=bar)
    if res.stopped:
        print(f"opener export: interrupted: nothing written to {export.shown(args.out)}", file=sys.stderr)
        return sig.status(EXIT_FAILED)
    print(export.one_line(res.summary()))
    for w in res.warnings(args.log):
        print(f"opener export: warning: {export.one_line(w)}", file=sys.stderr)
    return EXIT_OK
