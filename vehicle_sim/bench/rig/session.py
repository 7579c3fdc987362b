"""`opener run`: the energy manager, the plant and the recorder, on one bus.

On a real bus (vcan0, or whatever was named) the ECU and the plant are two
separate processes (``python -m firmware_py`` and ``python -m vehicle_sim``)
and this process records every frame to MCAP, with the ECU's internal state
arriving as JSON lines on the ECU's stdout. Where no vcan0 exists and no bus
was named, all three run in this process, as threads on python-can's
in-process ``virtual`` bus - still through the encoded frames, the protocol
and the recorder.
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import can
import orjson

from dbc import load_database
from dbc.bus import describe, open_bus
from dbc.codec import Codec, default_codec
from dbc.errors import EXIT_FAILED, OpenerError
from dbc.faults import FaultyBus, faults_from_args
from firmware_py.calibration import load_calibration
from firmware_py.energy_manager import EnergyManager
from firmware_py.runtime import EcuRuntime
from vehicle_sim.bench.logs.mcap_log import McapLog
from vehicle_sim.node.can_node import LockstepError
from vehicle_sim.node.main import build_parser, drive, report_dict
from vehicle_sim.options import resolve_cycle, resolve_plant

ROOT = Path(__file__).resolve().parents[3]
LOG_DIR = ROOT / "logs"


class RigError(OpenerError, RuntimeError):
    """The rig could not run; the message is one line."""

    code = EXIT_FAILED  # the run could not go on


@dataclass
class RigConfig:
    cycle_args: list[str]          # --cycle X / --cycle-file F, --duration S
    plant_args: list[str]          # --sync/--no-sync, --hold-temperatures, ...
    cal_args: list[str]            # --ecu-calibration, --motor-map, --predictor
    strategy: str
    mode: str = "lockstep"
    bus: dict | None = None        # None: embedded virtual bus
    log_path: Path | None = None
    ack_timeout: float = 2.0
    quiet: bool = False
    fault_args: list[str] = field(default_factory=list)   # --fault SPEC ... / --scenario FILE, for both nodes
    dbc: Path | None = None        # None: the shipped dbc/opener.dbc
    metadata: dict = field(default_factory=dict)  # more for the log's "opener" record (e.g. course, run, seed)

    def codec(self):
        if self.dbc is None:
            return default_codec()

        return Codec(load_database(self.dbc))

    @property
    def dbc_args(self) -> list[str]:
        return ["--dbc", str(self.dbc)] if self.dbc is not None else []


def default_log_path(cycle: str, strategy: str, mode: str) -> Path:
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    return LOG_DIR / f"{stamp}_{cycle}_{strategy}_{mode}.mcap"


def _bus_args(cfg: dict) -> list[str]:
    out = ["-i", str(cfg["interface"]), "-c", str(cfg["channel"])]
    if cfg.get("bitrate"):
        out += ["-b", str(cfg["bitrate"])]
    return out


def _die_with_parent() -> None:
    """In the child, before exec: end with the rig (PR_SET_PDEATHSIG). A rig killed with
    SIGKILL cannot stop its children; without this an ECU and a plant would drive on,
    unrecorded, holding the bus."""
    if not sys.platform.startswith("linux"):
        return  # elsewhere the children end by their own timeouts (ack, idle)

    ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM, 0, 0, 0)  # PR_SET_PDEATHSIG: a clean stop, as Ctrl-C


def _child_setup(pin):
    def setup() -> None:
        _die_with_parent()
        if pin is not None:
            pin()
    return setup


def _pinning(mode: str):
    """CPU placement on machines with two or more CPUs.

    Lock-step: ECU and plant take turns, so they share one CPU and the recorder
    gets the others - recording never preempts the tick's critical path.
    Real time: the ECU gets a CPU of its own (with SCHED_FIFO where allowed),
    the plant and the recorder share the rest.
    Returns (ecu preexec, plant preexec, description, cpus of this process), or Nones."""
    if not hasattr(os, "sched_setaffinity"):
        return None, None, None, None
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        return None, None, None, None
    first, rest = {cpus[0]}, set(cpus[1:])

    def pin(cpuset):
        return lambda: os.sched_setaffinity(0, cpuset)

    if mode == "lockstep":
        return pin(first), pin(first), f"ECU and plant on CPU {sorted(first)}, recorder on CPU {sorted(rest)}", rest
    return pin(first), pin(rest), f"ECU on CPU {sorted(first)}, plant and recorder on CPU {sorted(rest)}", rest


def _say_recording_stopped(why: str) -> None:
    # At once, on stderr: a long run should not find out at its end that it went unrecorded.
    print(f"opener run: {why}; the ECU and the plant keep running", file=sys.stderr, flush=True)


def run_two_process(cfg: RigConfig, stop: threading.Event, log=print) -> dict[str, Any]:
    """ECU and plant as child processes on cfg.bus; recorder here."""
    codec = cfg.codec()
    ecu_pre, plant_pre, placement, mine = _pinning(cfg.mode)
    previous = os.sched_getaffinity(0) if mine else None
    if mine:
        os.sched_setaffinity(0, mine)
    rec_bus = open_bus(cfg.bus, recorder=True)
    mlog = McapLog(cfg.log_path, codec, metadata={"bus": describe(cfg.bus), "mode": cfg.mode, "strategy": cfg.strategy,
                                                  "topology": "two processes", "argv": " ".join(sys.argv),
                                                  "recorder_rcvbuf_bytes": getattr(rec_bus, "rcvbuf_bytes", 0),
                                                  **cfg.metadata}, bus=rec_bus,
                   strict=False, on_fail=_say_recording_stopped)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    report_file = Path(tempfile.mkstemp(prefix="opener-plant-", suffix=".json")[1])
    ecu_cmd = [sys.executable, "-m", "firmware_py", "--mode", cfg.mode, "--exit-on-stop", "--emit-state",
               "--strategy", cfg.strategy, *cfg.cal_args, *_bus_args(cfg.bus), *cfg.dbc_args, *cfg.fault_args]
    if cfg.mode == "realtime":
        ecu_cmd += ["--idle-timeout", "5"]
    plant_cmd = [sys.executable, "-m", "vehicle_sim", *cfg.cycle_args, *cfg.plant_args, "--mode", cfg.mode,
                 "--report", str(report_file), "--ack-timeout", str(cfg.ack_timeout), *_bus_args(cfg.bus),
                 *cfg.dbc_args, *cfg.fault_args]
    ecu = subprocess.Popen(ecu_cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, preexec_fn=_child_setup(ecu_pre))
    ecu_summary: dict = {}
    ecu_err: list[str] = []

    def pump_state() -> None:
        for line in ecu.stdout:
            try:
                rec = orjson.loads(line)
            except orjson.JSONDecodeError:
                continue
            if "_summary" in rec:
                ecu_summary.update(rec["_summary"])
            else:
                mlog.state(time.time_ns(), rec)

    def pump_err() -> None:
        for line in ecu.stderr:
            text = line.decode(errors="replace").rstrip()
            ecu_err.append(text)
            mlog.event("ecu", line=text)

    plant_err: list[str] = []

    def pump_plant_err() -> None:
        for line in plant.stderr:
            text = line.decode(errors="replace").rstrip()
            plant_err.append(text)
            mlog.event("plant", line=text)  # the plant's own log (e.g. command timeouts) goes into the log

    threads = [threading.Thread(target=pump_state, daemon=True), threading.Thread(target=pump_err, daemon=True)]
    for t in threads:
        t.start()
    plant = subprocess.Popen(plant_cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env, preexec_fn=_child_setup(plant_pre))
    threads.append(threading.Thread(target=pump_plant_err, daemon=True))
    threads[-1].start()
    mlog.event("run-start", cycle=" ".join(cfg.cycle_args), strategy=cfg.strategy, mode=cfg.mode)
    stopped_early = False
    try:
        while plant.poll() is None:
            if stop.wait(0.2) and not stopped_early:
                stopped_early = True
                plant.send_signal(signal.SIGTERM)
        if plant.returncode != 0 and ecu.poll() is None:
            ecu.terminate()  # the plant is gone: no stop frame will come, end the ECU now
        try:
            ecu.wait(timeout=15)
        except subprocess.TimeoutExpired:
            ecu.terminate()
            ecu.wait(timeout=5)
    finally:
        for p in (plant, ecu):
            if p.poll() is None:
                p.kill()
        for t in threads:
            t.join(timeout=5)
        mlog.event("run-end", stopped_early=stopped_early)
        mlog.close()  # drains the bus until it goes quiet, then finishes the file
        rec_bus.shutdown()
        if previous:
            os.sched_setaffinity(0, previous)
    if plant.returncode != 0:
        report_file.unlink(missing_ok=True)
        errs = [e for e in plant_err if e.startswith("sim: error:")]
        msg = errs[-1] if errs else (plant_err[-1] if plant_err else f"plant exited with {plant.returncode}")
        if plant.returncode < 0:
            msg = f"the plant process died (signal {-plant.returncode})"
        raise RigError(msg.removeprefix("sim: error: "))
    rep = orjson.loads(report_file.read_bytes())
    report_file.unlink(missing_ok=True)
    rep["ecu_log"] = ecu_err[-3:]
    if ecu_summary:
        rep["ecu_steps"] = ecu_summary.get("steps")
        rep["ecu_tx_by_id"] = ecu_summary.get("tx_by_id", {})
        rep["ecu_tx_frames"] = sum(rep["ecu_tx_by_id"].values())
        rep["ecu_rejected"] = ecu_summary.get("rejected", {})
        rep["ecu_foreign_frames"] = ecu_summary.get("foreign", 0)
        rep["ecu_send_retries"] = ecu_summary.get("send_retries", 0)
        rep["ecu_faults"] = ecu_summary.get("faults", {})
        rep["ecu_rx_errors"] = ecu_summary.get("rx_errors", {})
        rep["ecu_send_errors"] = ecu_summary.get("send_errors", {})
        if cfg.mode == "realtime":
            rep.update({f"ecu_{k}": ecu_summary.get(k) for k in ("lateness_p50_us", "lateness_p99_us", "lateness_max_us",
                                                                 "step_p50_us", "step_p99_us", "overruns", "rt_note")})
    elif ecu.returncode and ecu.returncode < 0:
        rep["ecu_died"] = f"signal {-ecu.returncode}"
    if mine:
        rep["cpu_pinning"] = placement
    return _finish(rep, mlog, cfg, "two processes")


def run_embedded(cfg: RigConfig, stop: threading.Event, log=print) -> dict[str, Any]:
    """ECU, plant and recorder in this process, on python-can's virtual bus."""
    args = build_parser().parse_args(cfg.cycle_args + cfg.plant_args + cfg.fault_args
                                     + ["--mode", cfg.mode, "--ack-timeout", str(cfg.ack_timeout)])
    cal_ns = _cal_namespace(cfg.cal_args)
    cal = load_calibration(cal_ns.get("--ecu-calibration"), cal_ns.get("--motor-map"), cal_ns.get("--predictor"))
    cycle = resolve_cycle(args)
    params, opts = resolve_plant(args)
    codec = cfg.codec()
    channel = f"opener-{os.getpid()}-{time.monotonic_ns()}"
    bus_cfg = {"interface": "virtual", "channel": channel}
    ecu_bus, plant_bus, rec_bus = (can.Bus(interface="virtual", channel=channel) for _ in range(3))
    mlog = McapLog(cfg.log_path, codec, metadata={"bus": describe(bus_cfg), "mode": cfg.mode, "strategy": cfg.strategy,
                                                  "topology": "embedded (one process)", "argv": " ".join(sys.argv),
                                                  **cfg.metadata},
                   bus=rec_bus, strict=False, on_fail=_say_recording_stopped)

    faults = faults_from_args(args.fault, args.scenario, codec)
    holder: dict = {}
    if faults:
        ecu_bus = FaultyBus(ecu_bus, faults, "ecu", codec, lambda: holder["rt"].now_s if "rt" in holder else 0.0,
                            embedded=True, bus_clock=lambda: holder["rt"].bus_time() if "rt" in holder else 0.0)
    rt = EcuRuntime(EnergyManager(cal, cfg.strategy), codec, ecu_bus,
                    state_sink=lambda snap: mlog.state(time.time_ns(), snap))
    holder["rt"] = rt
    # Lock-step: the ECU is served cooperatively from the plant's thread (no thread
    # hand-offs per tick, same frames on the same bus). Real time: its own thread.
    th = None
    pump = None
    if cfg.mode == "lockstep":
        pump = rt.pump
    else:
        th = threading.Thread(target=rt.run_realtime, kwargs={"rt": False}, name="ecu", daemon=True)
        th.start()
    mlog.event("run-start", cycle=cycle.name, strategy=cfg.strategy, mode=cfg.mode)

    try:
        res, master = drive(args, cycle, params, opts, codec, plant_bus, stop,
                            lambda line: mlog.event("plant", line=line), pump=pump, faults=faults, embedded=True)
    except LockstepError as exc:
        mlog.event("run-stopped", error=str(exc))
        raise RigError(str(exc)) from None
    finally:
        if th is not None:
            time.sleep(0.05)
            th.join(timeout=10)
            rt.stop_event.set()
            th.join(timeout=5)
        else:
            rt.pump()
            rt._end_lockstep()
        mlog.event("run-end", stopped_early=stop.is_set())
        mlog.close()
        for b in (ecu_bus, plant_bus, rec_bus):
            b.shutdown()
    rep = report_dict(res, master, describe(bus_cfg), cfg.mode)
    if stop.is_set():
        rep["stopped_early"] = True
    s = rt.summary
    if s is not None:
        rep["ecu_steps"] = s.steps
        rep["ecu_tx_by_id"] = {hex(k): v for k, v in s.tx_by_id.items()}
        rep["ecu_tx_frames"] = sum(s.tx_by_id.values())
        sup = rt.assembler.supervisor
        rep["ecu_rejected"] = sup.counts() if sup else {}
        rep["ecu_foreign_frames"] = s.foreign
        rep["ecu_send_retries"] = rt.send_stats.retries
        rep["ecu_send_errors"] = dict(rt.send_stats.errors)
        rep["ecu_rx_errors"] = dict(rt.rx_errors)
        if isinstance(ecu_bus, FaultyBus):
            rep["ecu_faults"] = ecu_bus.stats.as_dict()
        if cfg.mode == "realtime":
            t = s.timing()
            rep.update({f"ecu_{k}": v for k, v in t.items()})
            rep["ecu_overruns"] = s.overruns
    return _finish(rep, mlog, cfg, "embedded")


def _cal_namespace(cal_args: list[str]) -> dict[str, str]:
    return {cal_args[i]: cal_args[i + 1] for i in range(0, len(cal_args) - 1, 2)}


def _finish(rep: dict, mlog: McapLog, cfg: RigConfig, topology: str) -> dict:
    rep["log"] = str(mlog.path)
    rep["strategy"] = cfg.strategy
    rep["topology"] = topology
    # After a write error only what was flushed before it is in the file.
    rep["recorded_frames"] = mlog.flushed_frames if mlog.failed else mlog.frames
    if mlog.rx_errors:
        rep["recorder_rx_errors"] = dict(mlog.rx_errors)
    rep["recorded_states"] = mlog.flushed_states if mlog.failed else mlog.states
    rep["recorded_by_id"] = {hex(k): v for k, v in mlog.frames_by_id.items()}
    sent = rep.get("plant_tx_frames", 0) + rep.get("ecu_tx_frames", 0)
    if not mlog.failed and not cfg.fault_args and "ecu_tx_frames" in rep and rep["recorded_frames"] < sent:
        # Frames on the bus the recorder never saw (its receive queue overflowed): the log is incomplete.
        rep["recorder_missed_frames"] = sent - rep["recorded_frames"]
    if mlog.failed:
        rep["recording_error"] = mlog.failed
    return rep
