"""``opener replay``: replay a recorded log's plant frames into the ECU and compare its outputs."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

from dbc.bus.keys import add_keys_arg, keys_for_bus
from dbc.bus.opening import open_bus
from dbc.bus.options import VIRTUAL_REACH, BusError, add_bus_args, describe, resolve, virtual_alone
from dbc.common.cli import finite_float
from dbc.common.errors import EXIT_FAILED, EXIT_OK, UsageError
from vehicle_sim.bench.logs import live, replay
from vehicle_sim.commands import progress
from vehicle_sim.commands.options import add_calibration_args

SPEED = (0.01, 1000.0)  # --speed: 100x slower (a 30 s log in 50 min) to 1000x faster


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser("replay", help="replay a recorded log's plant frames into the ECU and compare its outputs")
    p.add_argument("log", type=Path, metavar="LOG", help="an MCAP log recorded by opener run (or any recorder with the ECU on the bus)")
    p.add_argument("--realtime", action="store_true", help="send the frames over a bus at their recorded times")
    p.add_argument("--speed", type=finite_float(*SPEED), default=1.0, metavar="X",
                   help="real time: speed factor (2 = twice as fast; 0.01..1000; default 1)")
    p.add_argument("--strategy", metavar="BMx", help="ECU design (default: the one recorded in the log)")
    p.add_argument("--live", nargs="?", const=live.DEFAULT_ADDRESS, type=live.address_arg, metavar="HOST:PORT",
                   help=f"with --realtime: serve the frames sent and the ECU's answers live over the Foxglove "
                        f"WebSocket protocol (default {live.DEFAULT_ADDRESS}, loopback; port 0: a free one)")
    add_calibration_args(p)
    add_bus_args(p)
    add_keys_arg(p)
    progress.add_progress_arg(p)
    p.set_defaults(func=_do_replay)


def _do_replay(args: argparse.Namespace) -> int:
    # A log that cannot be read (LogError) is bad input: exit 2, its code.
    if args.live is not None and not args.realtime:
        raise UsageError("--live needs --realtime (a lock-step replay runs in this process, on no bus)")
    if args.realtime:
        cfg = resolve(args)
        if virtual_alone(cfg):
            raise BusError(f"no ECU in another process can answer on {describe(cfg)} "
                                  f"({VIRTUAL_REACH}): replay lock-step (without --realtime), or onto a bus "
                                  "python -m firmware_py shares (vcan0, udp_multicast)")
        keys = keys_for_bus(args.keys, cfg)  # the replayer is the plant on that bus: its keys
        bus = open_bus(cfg)
        stop = threading.Event()
        signal.signal(signal.SIGINT, lambda *a: stop.set())
        view = None
        try:
            with progress.bar(args, f"replay {args.log.name} x{args.speed:g}", None, "of the log") as bar:
                view = live.start(args.live, progress.say_through(
                    bar, lambda line: print(f"opener replay: {line}", flush=True, file=sys.stderr)))
                cmp, info = replay.replay_realtime(args.log, bus, args.speed, stop, live=view,
                                                   bus_name=str(cfg.get("channel")), keys=keys, on_progress=bar)
        finally:
            if view is not None:
                view.close()
            bus.shutdown()
        mode = f"real time x{args.speed:g} on {describe(cfg, bus)}"
    else:
        keys = keys_for_bus(args.keys, None)
        with progress.bar(args, f"replay {args.log.name}", None, "of the log") as bar:
            cmp, info = replay.replay_lockstep(args.log, args.strategy, args.ecu_calibration, args.motor_map, keys,
                                               on_progress=bar)
        mode = "lock-step, in-process"
    if info.get("ticks_in_log", 0) == 0:
        raise UsageError(f"{args.log}: no lock-step ticks in this log (nothing to replay)")
    if cmp.compared == 0 and cmp.missing == 0 and not cmp.incomplete:
        # ticks but no frame of the energy manager on either side: a log of the plant
        # alone (or crafted) holds nothing to judge the ECU by, which is not a mismatch
        raise UsageError(f"{args.log}: the log has {info['ticks_in_log']} lock-step ticks but no frame of the energy "
                         "manager to compare (record the ECU on the bus too)")
    print(replay.format_summary(cmp, info, mode))
    if cmp.truncated:
        print(f"opener replay: warning: {args.log} is truncated {cmp.truncated}", file=sys.stderr)
    for note in cmp.notes:
        print(f"opener replay: warning: {args.log}: {note}", file=sys.stderr)
    return EXIT_OK if cmp.ok else EXIT_FAILED  # the ECU's outputs differ from the log's (either mode): 1
