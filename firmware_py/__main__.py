"""``python -m firmware_py``: the energy manager as a process on a CAN bus.

    python -m firmware_py [-i socketcan -c vcan0] [--mode lockstep|realtime] [--strategy BM13]

In lock-step it waits for the plant's ticks (start the plant with
``python -m vehicle_sim`` in another terminal); in real time it runs its own
10 ms loop on whatever arrives. Ctrl-C or SIGTERM ends it cleanly.
"""

from __future__ import annotations

import argparse
import math
import queue
import sys
import threading
from pathlib import Path

import orjson

from dbc.bus.faulty import FaultyBus
from dbc.bus.keys import add_keys_arg
from dbc.bus.node import node_log, start_node, stop_on_signals
from dbc.bus.opening import rx_queue_drops
from dbc.bus.options import add_bus_args, describe
from dbc.common.cli import MAX_DURATION_S, OneLineParser, add_debug_arg, positive_float, run_main
from firmware_py.can_io import receive_ids
from firmware_py.core.calibration import load_calibration
from firmware_py.core.energy_manager import EnergyManager
from firmware_py.runtime import EcuRuntime, EcuSnapshot, state_record
from firmware_py.xcp.slave import ecu_slave, load_xcp_key, xcp_connection_line


def build_parser(prog: str = "python -m firmware_py") -> argparse.ArgumentParser:
    ap = OneLineParser(prog=prog, description="Energy-manager ECU process (10 ms step) on a CAN bus")
    add_bus_args(ap)
    ap.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                    help="lockstep (default): step when the plant's SIM_Sync says so; realtime: on this process's own "
                         "10 ms clock")
    ap.add_argument("--strategy", metavar="BMx", help="design to run (default: the calibration's strategy.active)")
    ap.add_argument("--ecu-calibration", type=Path, metavar="FILE",
                    help="ECU calibration (default firmware_py/cal/ecu.toml)")
    ap.add_argument("--motor-map", type=Path, metavar="FILE",
                    help="generated split tables (default firmware_py/cal/motor_map.npz)")
    ap.add_argument("--predictor", type=Path, metavar="FILE", help="switch-predictor weights (predictive designs)")
    ap.add_argument("--dbc", type=Path, metavar="FILE", help="communication matrix (default dbc/opener.dbc)")
    add_keys_arg(ap)
    ap.add_argument("--duration", type=positive_float(MAX_DURATION_S, "s"), metavar="S",
                    help="real time: stop after S seconds (at most a day)")
    ap.add_argument("--exit-on-stop", action="store_true", help="lock-step: exit when the plant ends its run")
    ap.add_argument("--idle-timeout", type=positive_float(MAX_DURATION_S, "s"), metavar="S",
                    help="lock-step: exit after S seconds without frames")
    ap.add_argument("--no-rt-priority", action="store_true", help="real time: do not ask for SCHED_FIFO / mlockall")
    ap.add_argument("--emit-state", action="store_true", help="write the internal state per step as JSON lines to stdout")
    ap.add_argument("--xcp", action="store_true",
                    help="answer an XCP master (pyxcp, CANape, INCA) on the DBC's XCP_Cmd/XCP_Res ids: calibrate and "
                         "measure this ECU while it runs (docs/xcp.md; the A2L: opener a2l)")
    ap.add_argument("--fault", action="append", metavar="SPEC",
                    help="inject a fault into what this node sends (see dbc/bus/faults.py; repeatable)")
    ap.add_argument("--scenario", type=Path, metavar="FILE", help="TOML file of [[fault]] entries")
    ap.add_argument("--quiet", action="store_true", help="no start-up and end lines on stderr")
    add_debug_arg(ap)
    return ap


class StateWriter:
    """JSON lines on stdout, written off the control thread."""

    def __init__(self, stream) -> None:
        self._dumps = orjson.dumps
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.stream = stream
        self.t = threading.Thread(target=self._run, daemon=True)
        self.t.start()

    def __call__(self, item) -> None:
        self.q.put(item)

    def _run(self) -> None:
        out = self.stream.buffer if hasattr(self.stream, "buffer") else self.stream
        while True:
            rec = self.q.get()
            if rec is None:
                break
            if isinstance(rec, EcuSnapshot):
                rec = state_record(rec)
            try:
                out.write(self._dumps(rec) + b"\n")  # orjson writes NaN as null
            except BrokenPipeError:
                break
        try:
            out.flush()
        except BrokenPipeError:
            pass

    def close(self) -> None:
        self.q.put(None)
        self.t.join(timeout=10)


def _calibration_sink(writer, log):
    """Every calibration change: a line on stderr, and to the recorder with the state (JSON lines)."""
    def sink(rec: dict) -> None:
        log(f"ecu: xcp: tick {rec['tick']}: {rec['symbol']} {rec['old']:g} -> {rec['new']:g}")
        if writer is not None:
            writer({"_xcp": rec})
    return sink


def _timing_text(t: dict[str, float], overruns: int) -> str:
    """The real-time loop's timing for the end line; a loop that never stepped (stopped during its
    start) has no percentiles, and says so rather than print nan."""
    if not math.isfinite(t.get("step_p50_us", math.nan)):
        return f"no steps timed; overruns {overruns}"
    return (f"step p50 {t['step_p50_us']:.1f} us p99 {t['step_p99_us']:.1f} us; "
            f"lateness p50 {t['lateness_p50_us']:.0f} us p99 {t['lateness_p99_us']:.0f} us "
            f"max {t['lateness_max_us']:.0f} us; overruns {overruns}")


def main(argv: list[str] | None = None, prog: str = "python -m firmware_py") -> int:
    args = build_parser(prog).parse_args(argv)
    return run_main("ecu", _run, args, debug=args.debug)


def _run(args: argparse.Namespace) -> int:
    log = node_log(args)
    cal = load_calibration(args.ecu_calibration, args.motor_map, args.predictor)
    design = cal.design(args.strategy)
    node = start_node(args, "ecu", "plant", "running",
                      consumes=lambda codec: receive_ids(codec, args.xcp))  # acceptance filters: the EM's ids only
    codec, faults, cfg, secoc = node.codec, node.faults, node.cfg, node.secoc
    bus = raw_bus = node.bus
    writer = StateWriter(sys.stdout) if args.emit_state else None
    em = EnergyManager(cal, design.name)
    # CAN FD for XCP's DTOs only where --fd says so (udp_multicast's bus is FD-capable either way).
    xcp = ecu_slave(em, load_xcp_key(args.keys, cfg), log=lambda s: log(f"ecu: xcp: {s}"),
                    bitrate=int(cfg.get("bitrate") or 500_000), fd=bool(cfg.get("fd")),
                    data_bitrate=cfg.get("data_bitrate")) if args.xcp else None
    rt = EcuRuntime(em, codec, bus, state_sink=writer, log=log, secoc=secoc, xcp=xcp,
                    calibration_sink=_calibration_sink(writer, log) if xcp is not None else None)
    if faults:
        bus = rt.inject_faults(faults, log=log)
        log("ecu: injecting " + ", ".join(f.describe() for f in bus.faults))
    if xcp is not None:
        log(xcp_connection_line("ecu: XCP on CAN", cfg, codec, xcp))

    stop_on_signals(rt.stop_event)
    log(f"ecu: {design.name} on {describe(cfg, raw_bus)}, {args.mode}; waiting for the plant" if args.mode == "lockstep"
        else f"ecu: {design.name} on {describe(cfg, raw_bus)}, real time")
    try:
        if args.mode == "lockstep":
            summary = rt.run_lockstep(exit_on_stop=args.exit_on_stop, idle_timeout=args.idle_timeout)
        else:
            summary = rt.run_realtime(args.duration, rt=not args.no_rt_priority)
    finally:
        drops = rx_queue_drops(raw_bus)  # before shutdown closes the socket
        bus.shutdown()
    t = summary.timing()
    if writer is not None:
        sup = rt.assembler.supervisor
        writer({"_summary": {"steps": summary.steps, "mode": summary.mode, "stopped_by": summary.stopped_by,
                             "rejected": sup.counts() if sup else {}, "foreign": summary.foreign,
                             "send_retries": rt.send_stats.retries, "send_dropped": rt.send_stats.dropped,
                             "send_errors": dict(rt.send_stats.errors), "rx_errors": dict(rt.rx_errors),
                             "rejected_sync": summary.rejected_sync,
                             "cmac_skipped": {hex(k): v for k, v in summary.cmac_skipped.items()},
                             "secoc": secoc.report() if secoc is not None else None,
                             "faults": bus.stats.as_dict() if isinstance(bus, FaultyBus) else {},
                             "tx_by_id": {hex(k): v for k, v in summary.tx_by_id.items()},
                             "rx_frames": summary.rx_frames, "rx_queue_drops": drops, "duplicates": summary.duplicates, "gaps": summary.gaps,
                             "overruns": summary.overruns, "rt_note": summary.rt_note, **t}})
        writer.close()
    msg = f"ecu: {summary.steps} steps ({summary.stopped_by}); rx {summary.rx_frames} tx {summary.tx_frames} frames; "
    if summary.mode == "realtime":
        msg += _timing_text(t, summary.overruns)
    else:
        # Lock-step paces the step by the plant's ticks, not a clock: its steps are not timed.
        msg += "steps not timed (lock-step)"
        msg += f"; repeated ticks {summary.duplicates}, missed ticks {summary.gaps}"
    if drops:
        msg += f"; {drops} frames lost at the full receive queue"
    sup = rt.assembler.supervisor
    if sup is not None and sup.counts():
        msg += "; rejected " + ", ".join(f"{m} {c}" for m, c in sup.counts().items())
    log(msg)
    return 0


if __name__ == "__main__":
    sys.exit(main())
