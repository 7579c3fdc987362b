"""``opener record``: record any bus to an MCAP file until Ctrl-C."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path

from dbc import bus as busmod
from dbc.bus import add_bus_args
from dbc.errors import EXIT_FAILED, EXIT_OK
from firmware_py.shell import MAX_DURATION_S, positive_float
from vehicle_sim.bench.logs.mcap_log import McapLog, RecordingError


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser("record", help="record any bus to an MCAP file until Ctrl-C")
    add_bus_args(p)
    p.add_argument("file", type=Path, metavar="FILE")
    p.add_argument("--duration", type=positive_float(MAX_DURATION_S, "s"), metavar="S",
                   help="stop after S seconds (at most a day; without it: until Ctrl-C)")
    p.set_defaults(func=_do_record)


def _do_record(args: argparse.Namespace) -> int:
    cfg = busmod.resolve(args)
    bus = busmod.open_bus(cfg, recorder=True)
    try:
        log = McapLog(args.file, metadata={"bus": busmod.describe(cfg), "recorder": "opener record"}, bus=bus)
    except RecordingError as exc:
        bus.shutdown()
        raise RecordingError(str(exc), EXIT_FAILED) from None  # the recording itself failed: 1, not bad input
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *a: stop.set())
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    print(f"opener record: recording {busmod.describe(cfg)} to {args.file} (Ctrl-C to stop)", file=sys.stderr, flush=True)
    t0 = time.monotonic()
    while not stop.wait(0.2):
        if args.duration is not None and time.monotonic() - t0 >= args.duration:
            break
    log.close()
    bus.shutdown()
    print(f"opener record: {log.frames} frames to {args.file}" + (f"; {log.failed}" if log.failed else ""),
          file=sys.stderr)
    return EXIT_FAILED if log.failed else EXIT_OK
