"""``opener record``: record any bus to an MCAP file until Ctrl-C."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from dbc.bus.opening import open_bus
from dbc.bus.options import VIRTUAL_REACH, BusError, add_bus_args, describe, resolve, virtual_alone
from dbc.common.cli import MAX_DURATION_S, positive_float
from dbc.common.errors import EXIT_FAILED, EXIT_OK, EXIT_USAGE
from vehicle_sim.bench.logs.mcap_writer import McapLog, RecordingError
from vehicle_sim.commands.options import SignalStop, refuse_existing_log


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser("record", help="record any bus to an MCAP file until Ctrl-C")
    add_bus_args(p)
    p.add_argument("file", type=Path, metavar="FILE", help="the MCAP file to write (an existing file is refused "
                                                            "unless --overwrite)")
    p.add_argument("--duration", type=positive_float(MAX_DURATION_S, "s"), metavar="S",
                   help="stop after S seconds (at most a day; without it: until Ctrl-C)")
    p.add_argument("--overwrite", action="store_true", help="replace FILE if it exists")
    p.set_defaults(func=_do_record)


def _do_record(args: argparse.Namespace) -> int:
    refuse_existing_log(args.file, args.overwrite)
    cfg = resolve(args)
    if virtual_alone(cfg):
        raise BusError(f"nothing in this process sends on {describe(cfg)} ({VIRTUAL_REACH}): "
                              "it would record 0 frames; record udp_multicast or vcan0, or the rig's own run "
                              "with opener run --log")
    bus = open_bus(cfg, recorder=True)
    try:
        log = McapLog(args.file, metadata={"bus": describe(cfg, bus), "recorder": "opener record",
                                           "time": "bus receive time"}, bus=bus, overwrite=args.overwrite,
                      bus_name=str(cfg.get("channel")))
    except RecordingError as exc:
        bus.shutdown()
        if exc.code == EXIT_USAGE:
            raise  # the file appeared meanwhile: refused, as above
        raise RecordingError(str(exc), EXIT_FAILED) from None  # the recording itself failed: 1, not bad input
    with SignalStop() as sig:
        print(f"opener record: recording {describe(cfg, bus)} to {args.file} (Ctrl-C to stop)", file=sys.stderr,
              flush=True)
        deadline = None if args.duration is None else time.monotonic() + args.duration
        # Wake on the signal at once (the Event), else at the duration's end.
        sig.event.wait(None if deadline is None else max(0.0, deadline - time.monotonic()))
        log.close()
        bus.shutdown()
    print(f"opener record: {log.frames} frames to {args.file}" + (f"; {log.failed}" if log.failed else ""),
          file=sys.stderr)
    return EXIT_FAILED if log.failed else sig.status(EXIT_OK)
