"""``python -m vehicle_sim``: the plant as a process on a CAN bus, driving a cycle.

    python -m vehicle_sim --cycle nedc [-i socketcan -c vcan0] [--mode lockstep|realtime]

Lock-step: the plant is the master; it waits (up to --hello-timeout) for an
energy manager on the bus (``python -m firmware_py``), then drives the cycle
tick by tick. Real time: it drives the cycle at 10 ms steps of wall-clock
time against whatever the energy manager sends. Ctrl-C or SIGTERM ends the run
cleanly and reports the part driven.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np
import orjson

from dbc.bus.faulty import FaultyBus
from dbc.bus.keys import add_keys_arg
from dbc.bus.node import node_log, start_node, stop_on_signals
from dbc.bus.opening import rx_queue_drops
from dbc.bus.options import add_bus_args, describe
from dbc.common.cli import OneLineParser, add_debug_arg, positive_float, run_main
from dbc.common.rate import quiet_interpreter, realtime_setup
from dbc.common.units import TICK_S
from vehicle_sim.loop.report import format_report, print_json
from vehicle_sim.loop.runner import run_offline
from vehicle_sim.node.can_node import STALL_S, LockstepMaster, RealtimeMaster, plant_receive_ids
from vehicle_sim.node.recorder_gate import WINDOW, RecorderGate
from vehicle_sim.options import ack_timeout, add_cycle_args, add_plant_args, resolve_cycle, resolve_plant

HELLO_TIMEOUT_S = 3600.0  # how long the plant waits for an energy manager: an hour, 120 times the default 30 s


def build_parser(prog: str = "python -m vehicle_sim") -> argparse.ArgumentParser:
    ap = OneLineParser(prog=prog, description="Vehicle simulator process (plant + driver) on a CAN bus")
    add_cycle_args(ap)
    add_plant_args(ap)
    add_bus_args(ap)
    ap.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                    help="lockstep (default): pace the ECU tick by tick with SIM_Sync and wait for its EM_Ack; "
                         "realtime: run on this process's own 10 ms clock")
    ap.add_argument("--dbc", type=Path, metavar="FILE", help="communication matrix (default dbc/opener.dbc)")
    add_keys_arg(ap)
    ap.add_argument("--ack-timeout", type=ack_timeout(), default=2.0, metavar="S",
                    help="lock-step: wait this long for the EM's acknowledgement of a tick (default 2)")
    ap.add_argument("--stall-timeout", type=positive_float(HELLO_TIMEOUT_S, "s"), default=STALL_S, metavar="S",
                    help="lock-step: a tick unacknowledged this long over all its retries (backing off up to "
                         f"--ack-timeout apart) stops the run (default {STALL_S:g}; at least --ack-timeout)")
    ap.add_argument("--hello-timeout", type=positive_float(HELLO_TIMEOUT_S, "s"), default=30.0, metavar="S",
                    help="lock-step: wait this long for an energy manager to answer (default 30)")
    ap.add_argument("--report", type=Path, metavar="FILE", help="also write the report as JSON to FILE")
    ap.add_argument("--recorder-gate", type=_gate_fd, metavar="FD",
                    help="lock-step: a pipe the recorder writes the tick of each EM_Ack it holds into (opener run "
                         "passes it); the plant starts tick k once the recorder holds tick k - "
                         f"{WINDOW}, so no frame is lost at the recorder (default: none, no waiting)")
    ap.add_argument("--fault", action="append", metavar="SPEC",
                    help="inject a fault into what this node sends (see dbc/bus/faults.py; repeatable)")
    ap.add_argument("--scenario", type=Path, metavar="FILE", help="TOML file of [[fault]] entries")
    ap.add_argument("--json", action="store_true", help="print the report as one JSON object")
    ap.add_argument("--quiet", action="store_true", help="no report and no start-up lines (errors still print)")
    add_debug_arg(ap)
    return ap


def _gate_fd(text: str) -> int:
    """argparse ``type`` of ``--recorder-gate``: an open file descriptor of this process."""
    if not text.isascii() or not text.isdigit() or int(text) < 3 or int(text) > 65535:
        raise argparse.ArgumentTypeError(f"{text!r:.40} is not a file descriptor number (3..65535)")
    fd = int(text)
    try:
        os.fstat(fd)
    except OSError:
        raise argparse.ArgumentTypeError(f"file descriptor {fd} is not open in this process") from None
    return fd


def drive(args, cycle, params, opts, codec, bus, stop: threading.Event, log, pump=None, faults=None,
          embedded: bool = False, secoc=None):
    """Run the cycle over the bus; returns (RunResult, master). ``pump``: a cooperative
    ECU served from this thread (the embedded rig). ``faults``: injected into what the plant sends."""
    holder: dict[str, Any] = {}
    if faults:
        bus = FaultyBus(bus, faults, "plant", codec, lambda: holder["m"].tick * TICK_S if "m" in holder else 0.0,
                        embedded=embedded, log=log, owns_bus=False)
        holder["faulty"] = bus
        log("sim: injecting " + ", ".join(f.describe() for f in bus.faults))

    def make(plant):
        if args.mode == "lockstep":
            fd = getattr(args, "recorder_gate", None)
            gate = RecorderGate(fd, log=log) if fd is not None else None
            m = LockstepMaster(codec, bus, args.ack_timeout, args.hello_timeout, log, pump=pump, secoc=secoc, gate=gate,
                               stall_s=getattr(args, "stall_timeout", STALL_S))
        else:
            m = RealtimeMaster(codec, bus, log=log, secoc=secoc)
        holder["m"] = m
        if "faulty" in holder:
            holder["faulty"].secoc = m.port.secoc
        return m

    try:
        if args.mode == "realtime":
            note = realtime_setup(not getattr(args, "no_rt_priority", False))
            log(f"sim: real-time loop, {note}")
            with quiet_interpreter():
                res = run_offline(cycle, make, params, opts, stop=stop)
            res.extra["rt_note"] = note
        else:
            res = run_offline(cycle, make, params, opts, stop=stop)
    finally:
        if "faulty" in holder:
            holder["faulty"].shutdown()  # the wrapper only: the caller shuts its bus down
    if "faulty" in holder:
        res.extra["plant_faults"] = holder["faulty"].stats.as_dict()
    return res, holder["m"]


def report_dict(res, master, bus_desc: str, mode: str) -> dict:
    m = dict(res.metrics)
    m["wall_s"] = res.wall_s
    m["mode"] = mode
    m["bus"] = bus_desc
    st = master.port.stats
    m["plant_tx_frames"] = st.tx
    m["plant_tx_by_id"] = {hex(k): v for k, v in st.tx_by_id.items()}
    m["plant_rx_by_id"] = {hex(k): v for k, v in st.rx_by_id.items()}
    m["lockstep_retries"] = st.retries
    m["lockstep_retried_ticks"] = st.retried_ticks
    m["lockstep_longest_wait_s"] = st.longest_wait_s
    m["plant_not_em_by_id"] = {hex(k): v for k, v in st.not_em.items()}
    port = master.port
    m["command_rejects"] = dict(port.cmd_e2e.rejected)
    m["status_rejects"] = dict(port.status_e2e.rejected)
    m["command_timeout_ticks"] = port.timeout_ticks
    m["command_timeouts"] = port.timeout_episodes
    m["send_retries"], m["send_dropped"] = port.send_stats.retries, port.send_stats.dropped
    m["send_errors"], m["rx_errors"] = dict(port.send_stats.errors), dict(port.stats.rx_errors)
    m["plant_foreign_frames"] = port.stats.foreign
    m["foreign_syncs"] = len(port.stats.foreign_syncs)
    if port.secoc is not None:
        m["plant_secoc"] = port.secoc.report()
        m["plant_unsent_no_session"] = port.unsent_no_session
    if "plant_faults" in res.extra:
        m["plant_faults"] = res.extra["plant_faults"]
    m["ticks"] = getattr(master, "tick", None)
    if getattr(master, "gate", None) is not None:
        m["recorder_gate"] = master.gate.report()
    if mode == "realtime":
        lat = np.array(master.lateness_us) if master.lateness_us else np.zeros(1)
        m["plant_lateness_p50_us"] = float(np.percentile(lat, 50))
        m["plant_lateness_p99_us"] = float(np.percentile(lat, 99))
        m["plant_lateness_max_us"] = float(lat.max())
        m["plant_overruns"] = master.overruns
    return m


def main(argv: list[str] | None = None, prog: str = "python -m vehicle_sim") -> int:
    args = build_parser(prog).parse_args(argv)
    # "sim: error: ..." is what the rig looks for on the plant's stderr (bench/rig/session.py)
    return run_main("sim", _run, args, debug=args.debug)


def _run(args: argparse.Namespace) -> int:
    log = node_log(args)
    cycle = resolve_cycle(args)
    params, opts = resolve_plant(args)
    node = start_node(args, "sim", "energy manager", "driving",
                      consumes=plant_receive_ids)  # acceptance filters: the plant's ids only
    codec, faults, cfg, secoc, bus = node.codec, node.faults, node.cfg, node.secoc, node.bus
    stop = threading.Event()
    stop_on_signals(stop)
    bus_desc = describe(cfg, bus)  # what was opened (CAN FD read off the bus)
    log(f"sim: {cycle.name} ({cycle.duration_s:.0f} s) on {bus_desc}, {args.mode}")
    try:
        res, master = drive(args, cycle, params, opts, codec, bus, stop, log, faults=faults,
                            secoc=secoc)  # LockstepError: exit 1
    finally:
        drops = rx_queue_drops(bus)  # before shutdown closes the socket
        bus.shutdown()
    rep = report_dict(res, master, bus_desc, args.mode)
    rep["plant_rx_queue_drops"] = drops
    if stop.is_set():
        rep["stopped_early"] = True
    if args.report:
        args.report.write_bytes(orjson.dumps(rep, option=orjson.OPT_SERIALIZE_NUMPY))
    if args.json:
        print_json(rep)
    elif not args.quiet:
        rep.setdefault("strategy", "ECU on the bus")
        rep["plant"] = f"{params.meta.name} {params.meta.version}"
        rep["sync"], rep["hold_temperatures_c"] = opts.sync, opts.hold_temperatures_c
        rep["real_time_factor"] = rep["duration_s"] / res.wall_s if res.wall_s else None
        print(format_report(rep, cycle, "strategy"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
