"""``opener run``: the main job - ECU + plant + recorder over CAN, one driving cycle, report and MCAP log."""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

from dbc.bus.faults import faults_from_args
from dbc.bus.keys import add_keys_arg, keys_for_bus
from dbc.bus.opening import open_bus
from dbc.bus.options import add_bus_args
from dbc.codec import load_rig_codec
from dbc.common.errors import EXIT_FAILED, EXIT_LOG_LOST, EXIT_OK
from dbc.secoc import SecOC
from vehicle_sim.bench.logs import live
from vehicle_sim.bench.offline.simulate import JSON_KEYS, BackgroundReference, add_thesis
from vehicle_sim.bench.rig import session
from vehicle_sim.bench.rig.config import LOG_DIR_RULE, RigConfig, default_log_path
from vehicle_sim.commands import progress
from vehicle_sim.commands.options import (
    SignalStop,
    add_calibration_args,
    choose_bus,
    passthrough_calibration,
    passthrough_cycle,
    passthrough_plant,
    refuse_existing_log,
    resolve_calibration,
    strategy_name,
)
from vehicle_sim.loop.metrics import improvement_pct
from vehicle_sim.loop.report import format_report, print_json
from vehicle_sim.options import ack_timeout, add_cycle_args, add_plant_args, resolve_cycle, resolve_plant


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser("run", help="the main job: ECU + plant + recorder over CAN, one driving cycle, report and MCAP log")
    add_cycle_args(p)
    p.add_argument("--strategy", metavar="BMx", help="ECU design (default: the calibration's active one, BM13)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                   help="lockstep (default): the plant paces the ECU tick by tick over CAN, as fast as both can go, "
                        "reproducible frame for frame; realtime: both run on their own 10 ms clocks, as in a car")
    add_bus_args(p)
    p.add_argument("--log", type=Path, metavar="FILE",
                   help=f"MCAP file (default <time>-<pid>-<token>_<cycle>_<strategy>_<mode>.mcap in {LOG_DIR_RULE}); an existing "
                        "file is refused unless --overwrite")
    p.add_argument("--overwrite", action="store_true", help="replace the --log file if it exists")
    p.add_argument("--embedded", action="store_true",
                   help="run all three in this process on python-can's virtual bus even where vcan0 exists")
    p.add_argument("--ack-timeout", type=ack_timeout(), default=2.0, metavar="S", help="lock-step: wait this long for the ECU's acknowledgement of a tick before its first retry (default 2)")
    p.add_argument("--fault", action="append", metavar="SPEC",
                   help="inject a fault, e.g. drop:VEH_Pedals@10-11, freeze:front_stator_c@5, kill:ecu@20, or an attack by a "
                        "third node on the bus: spoof:EM_TorqueCmd@15-25[,frame=extended|error|fd], "
                        "replay:EM_TorqueCmd@15-25, forge-stop@25 (repeatable; docs/robustness.md)")
    p.add_argument("--scenario", type=Path, metavar="FILE", help="TOML scenario file of [[fault]] entries")
    p.add_argument("--dbc", type=Path, metavar="FILE",
                   help="communication matrix for both nodes and the recorder (default dbc/opener.dbc)")
    add_keys_arg(p)
    p.add_argument("--xcp", action="store_true",
                   help="the ECU answers an XCP master (pyxcp, CANape, INCA) on the DBC's XCP ids: measure and calibrate "
                        "it while the car drives; every calibration change goes into the log (/xcp/calibration) and "
                        "replays (docs/xcp.md)")
    add_plant_args(p)
    add_calibration_args(p)
    p.add_argument("--live", nargs="?", const=live.DEFAULT_ADDRESS, type=live.address_arg, metavar="HOST:PORT",
                   help=f"serve the log's channels live over the Foxglove WebSocket protocol while the car drives "
                        f"(default {live.DEFAULT_ADDRESS}, loopback; port 0: a free one; docs/rig.md)")
    p.add_argument("--json", action="store_true", help="print one JSON object (the keys of simulate --json, plus log)")
    p.add_argument("--no-reference", action="store_true",
                   help="skip the BM5 reference (an offline run of the same cycle and set-up, in a process of its own "
                        "while the rig runs): no ΔSOC_imp")
    progress.add_progress_arg(p)
    p.set_defaults(func=_do_run)


def _do_run(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    cyc = resolve_cycle(args)          # validate everything before starting anything
    params, opts = resolve_plant(args)
    cal = resolve_calibration(args)
    strategy = strategy_name(cal, args.strategy or cal.ecu.strategy)
    cfg_bus, note = choose_bus(args)
    refuse_existing_log(args.log, args.overwrite)
    log_path = args.log or default_log_path(cyc.name, strategy, args.mode)
    cal_args = passthrough_calibration(args)
    codec, warnings = load_rig_codec(args.dbc)  # a malformed DBC, or one the rig cannot run on: one line now
    faults_from_args(args.fault, args.scenario, codec)  # so is a bad fault spec
    keys = keys_for_bus(args.keys, cfg_bus) if codec.secured else None  # a key file that cannot be used: one line now
    if keys is not None:
        SecOC(codec, keys, "plant")  # ... and one that lacks a node's key
        note += f"; SecOC with {keys.describe()}"
    for w in warnings:
        print(f"opener run: warning: {w}", file=sys.stderr, flush=True)
    fault_args = [a for spec in (args.fault or []) for a in ("--fault", spec)]
    if args.scenario:
        fault_args += ["--scenario", str(args.scenario)]
    cfg = RigConfig(passthrough_cycle(args), passthrough_plant(args), cal_args, strategy, args.mode, cfg_bus,
                        log_path, args.ack_timeout, fault_args=fault_args, dbc=args.dbc, overwrite=args.overwrite,
                        live=args.live, keys=args.keys, xcp=args.xcp)
    if args.xcp:
        note += "; XCP on CAN (docs/xcp.md)"
        if cfg_bus is None:   # the two-process ECU prints its own connection line (ids, bitrate, A2L, EPK)
            print("opener run: XCP: the embedded rig's bus is inside this process, no external master can reach "
                  "it; for a master: scripts/xcp_rig.sh, or -i udp_multicast / -i socketcan -c vcan0 (docs/xcp.md)",
                  file=sys.stderr, flush=True)
    if not args.json:
        print(f"opener run: {note}", flush=True)
    # A RigError (the run could not go on) ends the command with its code, 1.
    if cfg_bus is not None:
        open_bus(cfg_bus).shutdown()  # one-line error now if it cannot be opened
    # The ΔSOC_imp reference: BM5 offline, in a process of its own while the rig runs.
    ref = None if args.no_reference or strategy == "BM5" else BackgroundReference(
        cyc, params, opts, args.ecu_calibration, args.motor_map)
    if ref is not None and ref.skipped:
        # The main job needs only the bus: without the reference there is no ΔSOC_imp, nothing else.
        print(f"opener run: {ref.skipped}; the run goes on without ΔSOC_imp", file=sys.stderr, flush=True)
    try:
        with SignalStop() as sig, progress.bar(args, f"{cyc.name} {strategy} {args.mode}",
                                               getattr(cyc, "duration_s", None)) as bar:
            # What the rig says while it runs (the live view's address): status, so on stderr, one flushed
            # line each; stdout holds the result alone (the report, or --json's object).
            say = progress.say_through(bar, lambda line: print(f"opener run: {line}", flush=True, file=sys.stderr))
            rep = session.run(cfg, sig.event, say, on_progress=bar)
    except BaseException:
        if ref is not None:
            ref.cancel()
        raise
    rep["plant"] = f"{params.meta.name} {params.meta.version}"
    rep["setup"], rep["sync"], rep["hold_temperatures_c"] = opts.setup, opts.sync, opts.hold_temperatures_c
    dur = rep.get("duration_s") or cyc.duration_s
    rep["real_time_factor"] = dur / rep["wall_s"] if rep.get("wall_s") else None
    if args.strategy is None:
        rep["strategy_why"] = "default: the calibration's strategy.active"
    reference(rep, ref, strategy, args)
    add_thesis(rep, cyc.name, strategy, opts.sync,
               whole=not rep.get("stopped_early") and args.duration is None and not args.cycle_file)
    rep["wall_total_s"] = time.perf_counter() - t0  # the whole command: checks, rig, recorder, reference
    if args.json:
        obj = {k: rep.get(k) for k in JSON_KEYS if k != "policy"}
        obj.update({k: v for k, v in rep.items() if k not in obj})
        print_json(obj)
    else:
        shown = cyc.truncated(dur) if rep.get("stopped_early") else cyc
        print(format_report(rep, shown, "strategy"))
        print(f"  mode                       {args.mode}, {rep['topology']} on {rep['bus']}")
        print(f"  frames                     plant sent {rep['plant_tx_frames']}, ECU sent {rep.get('ecu_tx_frames', '?')}, "
              f"recorded {rep['recorded_frames']} (+{rep['recorded_states']} ECU states)")
        if args.mode == "realtime":
            print(f"  ECU timing                 {ecu_timing(rep)}")
        if rep.get("ecu_rx_queue_drops"):
            print(f"  ECU receive queue          {rep['ecu_rx_queue_drops']} frames dropped by the kernel "
                  "(the ECU was starved longer than its queue lasts)")
        if rep.get("plant_rx_queue_drops"):
            print(f"  plant receive queue        {rep['plant_rx_queue_drops']} frames dropped by the kernel "
                  "(the plant was starved longer than its queue lasts)")
        for line in supervision_lines(rep, args.fault, args.scenario):
            print(line)
        if rep.get("stopped_early"):
            print("  stopped early (signal): the report covers the part driven")
        if rep.get("recording_error"):
            print(f"  RECORDING: {rep['recording_error']}")
        if rep.get("recorder_missed_frames"):
            print(f"  RECORDING: the recorder missed {rep['recorder_missed_frames']} frames the nodes sent "
                  f"({', '.join(f'{k} {v}' for k, v in (rep.get('recorder_missing_by_node') or {}).items())})")
        loss = rep.get("recorder_losses")
        if loss:
            said = [f"{loss['kernel_drops']} dropped at its receive queue" if loss.get("kernel_drops") else "",
                    f"{loss['counter_gap_frames']} missing by their counters" if loss.get("counter_gap_frames") else ""]
            where = f" at {loss['gap_ticks']} ticks ({loss['gap_tick_ranges']})" if loss.get("gap_ticks") else ""
            print(f"  RECORDING: frames lost: {', '.join(x for x in said if x)}{where}; the log says so "
                  "(/rig/events, metadata opener.recording), and replay ends INCOMPLETE LOG")
        print(f"log: {rep['log']}" + (" (incomplete)" if rep.get("recording_error") else ""))
    failed = node_failure(rep)
    if failed:
        # After the report (it says what there is): a run whose ECU never drove is no result.
        print(f"opener run: error: {failed}", file=sys.stderr, flush=True)
        return EXIT_FAILED
    # The run itself is reported; a log that is missing or cut short is still a failure of the job.
    return EXIT_LOG_LOST if rep.get("recording_error") else sig.status(EXIT_OK)


def _finite(x: object) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


def ecu_timing(rep: dict) -> str:
    """The real-time ECU's timing line; an ECU that never stepped (or left no summary) has none."""
    if not _finite(rep.get("ecu_lateness_p50_us")):
        return f"no steps timed (overruns {rep.get('ecu_overruns', '?')})"
    return (f"lateness p50 {rep['ecu_lateness_p50_us']:.0f} us, p99 {rep['ecu_lateness_p99_us']:.0f} us, "
            f"max {rep['ecu_lateness_max_us']:.0f} us, overruns {rep.get('ecu_overruns')}")


def node_failure(rep: dict) -> str | None:
    """Why this run is no result although the plant drove it to its end, in one line, or None:
    the ECU died, never stepped, or never set up the SecOC session without which the plant sends
    no authenticated frame (a real-time run went 60 s that way, 0.00 km, and exited 0)."""
    last = next((ln for ln in reversed(rep.get("ecu_log") or []) if ln.strip()), None)
    said = f" (its last line: {last})" if last else ""
    if rep.get("ecu_died"):
        return f"the ECU process died ({rep['ecu_died']}) before its end{said}"
    if "ecu_steps" not in rep:
        return f"the ECU ended without its summary{said}"
    interrupted = rep.get("stopped_early")  # stopped before the ECU could: Ctrl-C's 130 says it
    if not rep.get("ecu_steps") and not interrupted:
        return f"the ECU never stepped{said}"
    sec = rep.get("plant_secoc")
    if isinstance(sec, dict) and not sec.get("sessions") and not interrupted:
        unsent = rep.get("plant_unsent_no_session")
        return ("the ECU never set up its SecOC session with the plant"
                + (f": the plant could send {unsent} authenticated frames to no one" if unsent else "")
                + ": it never answered the handshake")
    return None


def reference(rep: dict, ref: BackgroundReference | None, strategy: str, args: argparse.Namespace) -> None:
    """ΔSOC_imp against BM5 into ``rep`` (or ``reference_why``: why there is none)."""
    rep["reference"] = "BM5"
    if args.no_reference:
        rep["reference_why"] = "--no-reference"
    elif strategy == "BM5":
        rep["dsoc_imp_pct"] = 0.0
    else:
        assert ref is not None  # the command starts one for every run but these two
        if rep.get("stopped_early"):
            ref.cancel()
            rep["reference_why"] = "stopped early: the reference covers the whole cycle"
        elif node_failure(rep):
            # Against a reference that drove, a run whose ECU did not "saves" all of its charge (100 %).
            ref.cancel()
            rep["reference_why"] = "no result to compare: the ECU did not drive (said below)"
        else:
            got = ref.result()
            if isinstance(got, str):
                rep["reference_why"] = got
            else:
                rep["dsoc_imp_pct"] = improvement_pct(rep["dsoc_pct"], got["dsoc_pct"])
                rep["reference_dsoc_pct"] = got["dsoc_pct"]
                rep["reference_wall_s"] = got["wall_s"]
                rep["reference_waited_s"] = got["waited_s"]  # what it added to the command after the rig


def supervision_lines(rep: dict, faults, scenario) -> list[str]:
    """What the supervision on both sides saw, for the human report (nothing when all was well)."""
    def counts(d: dict) -> str:
        return ", ".join(f"{k} {v}" for k, v in sorted(d.items()))

    lines = []
    if faults or scenario:
        spec = ", ".join(faults or []) + (f" + scenario {scenario}" if scenario else "")
        done = {**{f"plant {k}": v for k, v in (rep.get("plant_faults") or {}).items() if k != "onset_s"},
                **{f"ECU {k}": v for k, v in (rep.get("ecu_faults") or {}).items() if k != "onset_s"}}
        lines.append(f"  faults injected            {spec}" + (f" ({counts(done)})" if done else ""))
    att = rep.get("attacker")
    if att:
        lines.append("  attacker (third node)      " + "; ".join(f"{a['attack']}: {a['injected']} frames injected"
                                                             for a in att["attacks"]))
    sync = ((rep.get("ecu_secoc") or {}).get("rejected") or {}).get("SIM_Sync")
    if sync:
        lines.append(f"  ECU SIM_Sync refused       {counts(sync)}")
    rej = rep.get("ecu_rejected") or {}
    if rej:
        lines.append("  ECU supervision            " + "; ".join(f"{m}: {counts(c)}" for m, c in sorted(rej.items())))
    plant = []
    if rep.get("command_timeouts"):
        plant.append(f"commands timed out {rep['command_timeouts']}x, traction off for {rep['command_timeout_ticks']} ticks")
    if rep.get("command_rejects"):
        plant.append("EM_TorqueCmd rejected: " + counts(rep["command_rejects"]))
    if rep.get("status_rejects"):
        plant.append("EM_Status rejected: " + counts(rep["status_rejects"]))
    if rep.get("plant_foreign_frames"):
        plant.append(f"{rep['plant_foreign_frames']} frames not of the matrix ignored (29-bit, error, remote, FD)")
    if rep.get("foreign_syncs"):
        plant.append(f"{rep['foreign_syncs']} SIM_Sync frames it did not send seen")
    if rep.get("torque_commands_clamped"):
        plant.append(f"{rep['torque_commands_clamped']} commands beyond the envelope clamped")
    if plant:
        lines.append("  plant supervision          " + "; ".join(plant))
    sends = rep.get("send_retries", 0) + (rep.get("ecu_send_retries") or 0)
    dropped = rep.get("send_dropped", 0)
    if sends or dropped:
        lines.append(f"  bus                        {sends} sends retried, {dropped} plant frames given up")
    return lines
