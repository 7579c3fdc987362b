"""Two processes: the ECU (``python -m firmware_py``) and the plant (``python -m vehicle_sim``) as
children on the named bus (vcan0, or whatever python-can opens), placed on separate CPUs where
there are two; this process records every frame, with the ECU's state arriving as JSON lines on
its stdout. The children die with their parent (PR_SET_PDEATHSIG)."""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import orjson

from dbc.bus.faults import attack_faults, faults_from_args
from dbc.bus.opening import open_bus
from dbc.bus.options import bus_argv, describe
from vehicle_sim.bench.logs import live as live_view
from vehicle_sim.bench.logs.mcap_writer import McapLog, RecordingError
from vehicle_sim.bench.rig import progress as rig_progress
from vehicle_sim.bench.rig.attacker import LISTENING
from vehicle_sim.bench.rig.config import RigConfig, RigError, log_provenance, recorder_keys
from vehicle_sim.bench.rig.report import finish, node_rejections, say_recording_stopped
from vehicle_sim.node.recorder_gate import GateWriter


def _bus_args(cfg: dict) -> list[str]:
    """The bus as python-can's options: each child opens the same one (fd, timing, filters, kwargs too)."""
    return bus_argv(cfg)



def _die_with_parent(parent: int | None = None) -> None:
    """In the child, before exec: end with the rig (PR_SET_PDEATHSIG). A rig killed with
    SIGKILL cannot stop its children; without this an ECU and a plant would drive on,
    unrecorded, holding the bus. ``parent``: the rig's pid, taken before the fork."""
    if not sys.platform.startswith("linux"):
        return  # elsewhere the children end by their own timeouts (ack, idle)
    # SIGKILL, not SIGTERM: with the rig gone nobody reads a node's report or state, and a
    # clean stop only kept the nodes on the bus (a lock-step plant waited its 2 s ack timeout
    # for an ECU that was gone too); whatever a node does with SIGTERM, this ends it.
    ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG
    if parent is not None and os.getppid() != parent:
        os._exit(1)  # the rig died between the fork and the line above: no signal will come


def _child_setup(pin):
    parent = os.getpid()

    def setup() -> None:
        _die_with_parent(parent)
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



def run_two_process(cfg: RigConfig, stop: threading.Event, log=print, on_progress=None) -> dict[str, Any]:
    """ECU and plant as child processes on cfg.bus; recorder here; with ``cfg.live`` a live view
    of the log's channels (its address said through ``log``), stopped with the run."""
    pinning = _pinning(cfg.mode)
    mine = pinning[3]
    previous = os.sched_getaffinity(0) if mine else None
    if mine:
        os.sched_setaffinity(0, mine)
    live = None
    try:
        # After the pinning (its threads stay off the nodes' CPU), before anything else starts
        # (an address in use is refused first).
        live = live_view.start(cfg.live, log)
        return _run_two_process(cfg, stop, live, pinning, on_progress)
    finally:
        if live is not None:
            live.close()
        if previous:
            os.sched_setaffinity(0, previous)


def _faults(cfg: RigConfig, codec) -> list:
    """The run's faults, read as the children read them (checked by ``opener run`` before)."""
    args = cfg.fault_args
    specs = [args[i + 1] for i in range(len(args) - 1) if args[i] == "--fault"]
    scenario = next((args[i + 1] for i in range(len(args) - 1) if args[i] == "--scenario"), None)
    return faults_from_args(specs, scenario, codec)


ATTACKER_START_S = 120.0   # the attacker's interpreter up and its bus open: ~1 s here, 10-30x that in an emulated guest


def _start_attacker(cfg: RigConfig, env: dict, mlog: McapLog, pin) -> tuple[subprocess.Popen, threading.Thread]:
    """The attacker as a third process on the bus (vehicle_sim.bench.rig.attacker), listening before
    the plant starts (RigError where it cannot); its lines go into the log. ``pin``: the plant's CPU
    placement - in lock-step it races the ECU on the nodes' CPU and leaves the recorder's alone (on
    the recorder's, udp_multicast lost a third of the attack window's frames at the recorder); in
    real time it stays off the ECU's CPU, as a node on a real bus would."""
    assert cfg.bus is not None  # a two-process run has a bus (session.run)
    cmd = [sys.executable, "-m", "vehicle_sim.bench.rig.attacker", *_bus_args(cfg.bus),
           *(["--dbc", str(cfg.dbc)] if cfg.dbc is not None else []), *cfg.fault_args]
    att = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, preexec_fn=_child_setup(pin))
    listening = threading.Event()
    said: list[str] = []

    def pump() -> None:
        assert att.stderr is not None  # stderr=PIPE
        for line in att.stderr:
            text = line.decode(errors="replace").rstrip()
            said.append(text)
            mlog.event("attacker", line=text)
            if text.startswith(LISTENING):
                listening.set()
        listening.set()  # it ended (a bus it could not open): no more waiting

    th = threading.Thread(target=pump, daemon=True)
    th.start()
    if not listening.wait(ATTACKER_START_S) or att.poll() is not None:
        att.kill()
        att.wait()
        th.join(timeout=5)
        why = next((x for x in reversed(said) if x), f"it did not say it was listening within {ATTACKER_START_S:g} s")
        raise RigError(f"the attacker could not start: {why.removeprefix('attacker: error: ')}")
    return att, th


def _stop_attacker(att: subprocess.Popen, th: threading.Thread) -> dict:
    """SIGTERM, then its report: the one JSON line it prints on its stdout."""
    if att.poll() is None:
        att.terminate()
    try:
        out, _ = att.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        att.kill()
        out, _ = att.communicate()
    th.join(timeout=5)
    try:
        got = orjson.loads(out.strip().splitlines()[-1]) if out.strip() else None
    except orjson.JSONDecodeError:
        got = None
    if isinstance(got, dict):
        return got
    return {"attacks": [], "injected": 0, "error": f"the attacker left no report (exit status {att.returncode})"}


def _read_report(path: Path) -> dict | None:
    """The plant's report file, or None where it was not written whole."""
    try:
        rep = orjson.loads(path.read_bytes())
    except (OSError, orjson.JSONDecodeError):
        return None
    return rep if isinstance(rep, dict) else None


def _run_two_process(cfg: RigConfig, stop: threading.Event, live, pinning, on_progress=None) -> dict[str, Any]:
    codec = cfg.codec()
    ecu_pre, plant_pre, placement, mine = pinning
    bus = cfg.bus
    assert bus is not None  # session.run sends a run here only with a bus
    rec_bus = open_bus(bus, recorder=True)
    # Lock-step: the plant starts tick k once this recorder holds tick k - WINDOW (vehicle_sim.node.recorder_gate).
    gate_r, gate = None, None
    if cfg.mode == "lockstep":
        gate_r, gate_w = os.pipe()
        gate = GateWriter(gate_w)
    try:
        provenance, attachments = log_provenance(cfg)
        assert cfg.log_path is not None  # every caller of a run names its log
        mlog = McapLog(cfg.log_path, codec, metadata={**provenance, "bus": describe(bus, rec_bus), "mode": cfg.mode,
                                                      "strategy": cfg.strategy, "topology": "two processes",
                                                      "argv": " ".join(sys.argv),
                                                      "recorder_rcvbuf_bytes": getattr(rec_bus, "rcvbuf_bytes", 0),
                                                      "faults": " ".join(cfg.fault_args), **cfg.metadata}, bus=rec_bus,
                       strict=False, on_fail=say_recording_stopped, overwrite=cfg.overwrite,
                       tick_time=cfg.mode == "lockstep", bus_name=str(bus.get('channel')), attachments=attachments,
                       tap=live, xcp=cfg.xcp, on_ack=gate.confirm if gate is not None else None,
                       keys=recorder_keys(cfg, codec, bus))
    except RecordingError:  # the log exists: refused before either process starts
        rec_bus.shutdown()
        if gate is not None:
            gate.close()
        if gate_r is not None:  # set with gate
            os.close(gate_r)
        raise
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    report_file = Path(tempfile.mkstemp(prefix="opener-plant-", suffix=".json")[1])
    ecu_cmd = [sys.executable, "-m", "firmware_py", "--mode", cfg.mode, "--exit-on-stop", "--emit-state",
               "--strategy", cfg.strategy, *cfg.cal_args, *_bus_args(bus), *cfg.dbc_args, *cfg.fault_args]
    if cfg.mode == "realtime":
        ecu_cmd += ["--idle-timeout", "5"]
    if cfg.xcp:
        ecu_cmd.append("--xcp")
    plant_cmd = [sys.executable, "-m", "vehicle_sim", *cfg.cycle_args, *cfg.plant_args, "--mode", cfg.mode,
                 "--report", str(report_file), "--ack-timeout", str(cfg.ack_timeout), *_bus_args(bus),
                 *cfg.dbc_args, *cfg.fault_args, *(["--recorder-gate", str(gate_r)] if gate_r is not None else [])]
    ecu = subprocess.Popen(ecu_cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, preexec_fn=_child_setup(ecu_pre))
    ecu_summary: dict = {}
    ecu_err: list[str] = []

    def pump_state() -> None:
        assert ecu.stdout is not None  # stdout=PIPE
        for line in ecu.stdout:
            try:
                rec = orjson.loads(line)
            except orjson.JSONDecodeError:
                continue
            if "_summary" in rec:
                ecu_summary.update(rec["_summary"])
            elif "_xcp" in rec:
                mlog.calibration(rec["_xcp"])
            else:
                mlog.state(time.time_ns(), rec)

    def pump_err() -> None:
        assert ecu.stderr is not None  # stderr=PIPE
        for line in ecu.stderr:
            text = line.decode(errors="replace").rstrip()
            ecu_err.append(text)
            mlog.event("ecu", line=text)

    plant_err: list[str] = []

    def pump_plant_err() -> None:
        assert plant.stderr is not None  # stderr=PIPE
        for line in plant.stderr:
            text = line.decode(errors="replace").rstrip()
            plant_err.append(text)
            mlog.event("plant", line=text)  # the plant's own log (e.g. command timeouts) goes into the log

    threads = [threading.Thread(target=pump_state, daemon=True), threading.Thread(target=pump_err, daemon=True)]
    for t in threads:
        t.start()
    attacker = att_report = None
    if attack_faults(_faults(cfg, codec)):
        try:
            attacker = _start_attacker(cfg, env, mlog, plant_pre)
        except RigError:
            ecu.kill()
            ecu.wait()
            for t in threads:
                t.join(timeout=5)
            report_file.unlink(missing_ok=True)
            mlog.close()
            rec_bus.shutdown()
            if gate is not None:
                gate.close()
            if gate_r is not None:  # set with gate
                os.close(gate_r)
            raise
    plant = subprocess.Popen(plant_cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env, preexec_fn=_child_setup(plant_pre),
                             pass_fds=(gate_r,) if gate_r is not None else ())
    if gate_r is not None:
        os.close(gate_r)   # the plant's end now; the plant alone holds it
    threads.append(threading.Thread(target=pump_plant_err, daemon=True))
    threads[-1].start()
    mlog.event("run-start", cycle=" ".join(cfg.cycle_args), strategy=cfg.strategy, mode=cfg.mode)
    stopped_early = False
    try:
        with rig_progress.watch(mlog, cfg.mode, on_progress):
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
        if attacker is not None:
            att_report = _stop_attacker(*attacker)
            mlog.event("attack-report", **att_report)
        for p in (plant, ecu):
            if p.poll() is None:
                p.kill()
        for t in threads:
            t.join(timeout=5)
        plant_rep = _read_report(report_file) if plant.returncode == 0 else None
        if plant_rep is not None:
            mlog.event("rejected", **node_rejections(ecu_summary, plant_rep))
        mlog.event("run-end", stopped_early=stopped_early)
        mlog.close()  # drains the bus until it goes quiet, then finishes the file
        rec_bus.shutdown()
        if gate is not None:
            gate.close()
    if plant.returncode != 0 or plant_rep is None:
        report_file.unlink(missing_ok=True)
        errs = [e for e in plant_err if e.startswith("sim: error:")]
        msg = errs[-1] if errs else (plant_err[-1] if plant_err else f"plant exited with {plant.returncode}")
        if plant.returncode < 0:
            msg = f"the plant process died (signal {-plant.returncode})"
        raise RigError(msg.removeprefix("sim: error: "))
    rep = plant_rep
    report_file.unlink(missing_ok=True)
    rep["ecu_log"] = ecu_err[-3:]
    if attacker is not None:
        rep["attacker"] = att_report
    if ecu_summary:
        rep["ecu_steps"] = ecu_summary.get("steps")
        rep["ecu_tx_by_id"] = ecu_summary.get("tx_by_id", {})
        rep["ecu_tx_frames"] = sum(rep["ecu_tx_by_id"].values())
        rep["ecu_rejected"] = ecu_summary.get("rejected", {})
        rep["ecu_foreign_frames"] = ecu_summary.get("foreign", 0)
        rep["ecu_rejected_sync"] = ecu_summary.get("rejected_sync", 0)
        rep["ecu_cmac_skipped"] = ecu_summary.get("cmac_skipped", {})
        if ecu_summary.get("secoc"):
            rep["ecu_secoc"] = ecu_summary["secoc"]
        rep["ecu_send_retries"] = ecu_summary.get("send_retries", 0)
        rep["ecu_faults"] = ecu_summary.get("faults", {})
        rep["ecu_rx_errors"] = ecu_summary.get("rx_errors", {})
        rep["ecu_rx_queue_drops"] = ecu_summary.get("rx_queue_drops")
        rep["ecu_send_errors"] = ecu_summary.get("send_errors", {})
        if cfg.mode == "realtime":
            rep.update({f"ecu_{k}": ecu_summary.get(k) for k in ("lateness_p50_us", "lateness_p99_us", "lateness_max_us",
                                                                 "step_p50_us", "step_p99_us", "overruns", "rt_note")})
    elif ecu.returncode and ecu.returncode < 0:
        rep["ecu_died"] = f"signal {-ecu.returncode}"
    if mine:
        rep["cpu_pinning"] = placement
    return finish(rep, mlog, cfg, "two processes")

