"""Embedded: the ECU, the plant and the recorder in this process on python-can's in-process
``virtual`` bus - where no vcan0 exists and no bus was named (a channel of its own), or on the
virtual bus named (its channel and keyword arguments) - still through the encoded frames,
the lock-step protocol and the recorder. In lock-step the ECU is served from the plant's thread
(no thread hand-off per tick); in real time it has its own thread."""

from __future__ import annotations

import os
import sys
import threading
import time
from typing import Any

from dbc.bus.faults import attack_faults, faults_from_args, node_faults
from dbc.bus.faulty import FaultyBus
from dbc.bus.keys import node_secoc
from dbc.bus.opening import open_bus
from dbc.bus.options import describe
from firmware_py.core.calibration import load_calibration
from firmware_py.core.energy_manager import EnergyManager
from firmware_py.runtime import EcuRuntime
from firmware_py.xcp.slave import XcpSlave, ecu_slave, load_xcp_key
from vehicle_sim.bench.logs import live as live_view
from vehicle_sim.bench.logs.mcap_writer import McapLog, RecordingError
from vehicle_sim.bench.rig import progress as rig_progress
from vehicle_sim.bench.rig.attacker import Attacker
from vehicle_sim.bench.rig.config import RigConfig, RigError, log_provenance, recorder_keys
from vehicle_sim.bench.rig.report import finish, node_rejections, say_recording_stopped
from vehicle_sim.node.can_node import LockstepError
from vehicle_sim.node.main import build_parser, drive, report_dict
from vehicle_sim.options import resolve_cycle, resolve_plant


def run_embedded(cfg: RigConfig, stop: threading.Event, log=print, on_progress=None) -> dict[str, Any]:
    """ECU, plant and recorder in this process, on python-can's virtual bus; with ``cfg.live``
    a live view of the log's channels (its address said through ``log``), stopped with the run."""
    live = live_view.start(cfg.live, log)  # first: an address in use is refused before anything starts
    try:
        return _run_embedded(cfg, stop, live, on_progress)
    finally:
        if live is not None:
            live.close()


def _run_embedded(cfg: RigConfig, stop: threading.Event, live, on_progress=None) -> dict[str, Any]:
    args = build_parser().parse_args(cfg.cycle_args + cfg.plant_args + cfg.fault_args
                                     + ["--mode", cfg.mode, "--ack-timeout", str(cfg.ack_timeout)])
    cal_ns = _cal_namespace(cfg.cal_args)
    cal = load_calibration(cal_ns.get("--ecu-calibration"), cal_ns.get("--motor-map"), cal_ns.get("--predictor"))
    cycle = resolve_cycle(args)
    params, opts = resolve_plant(args)
    codec = cfg.codec()
    bus_cfg = cfg.bus or {"interface": "virtual", "channel": f"opener-{os.getpid()}-{time.monotonic_ns()}"}
    channel = str(bus_cfg["channel"])
    ecu_bus, plant_bus, rec_bus = (open_bus(bus_cfg) for _ in range(3))
    try:
        provenance, attachments = log_provenance(cfg)
        assert cfg.log_path is not None  # every caller of a run names its log
        mlog = McapLog(cfg.log_path, codec, metadata={**provenance, "bus": describe(bus_cfg, rec_bus), "mode": cfg.mode, "strategy": cfg.strategy,
                                                      "topology": "embedded (one process)", "argv": " ".join(sys.argv),
                                                      "faults": " ".join(cfg.fault_args), **cfg.metadata},
                       bus=rec_bus, strict=False, on_fail=say_recording_stopped, overwrite=cfg.overwrite,
                       tick_time=cfg.mode == "lockstep", bus_name=channel, attachments=attachments, tap=live,
                       xcp=cfg.xcp, keys=recorder_keys(cfg, codec, bus_cfg))
    except RecordingError:  # the log exists: refused before anything ran
        for b in (ecu_bus, plant_bus, rec_bus):
            b.shutdown()
        raise

    faults = faults_from_args(args.fault, args.scenario, codec)
    attacks, faults = attack_faults(faults), node_faults(faults)
    say = (lambda line: mlog.event("rig", line=line))
    ecu_secoc, lines = node_secoc(codec, cfg.keys, bus_cfg, "ecu", say)
    plant_secoc, _ = node_secoc(codec, cfg.keys, bus_cfg, "sim", say)
    for line in lines:
        say(line)
    buses = [ecu_bus, plant_bus, rec_bus]
    attacker = None
    if attacks:
        buses.append(open_bus(bus_cfg))  # a third node: a connection of its own
        attacker = Attacker(codec, buses[-1], attacks, log=lambda line: mlog.event("attacker", line=line))
    em = EnergyManager(cal, cfg.strategy)
    rt = EcuRuntime(em, codec, ecu_bus, state_sink=lambda snap: mlog.state(time.time_ns(), snap), secoc=ecu_secoc,
                    xcp=_xcp_slave(em, cfg, bus_cfg, say) if cfg.xcp else None, calibration_sink=mlog.calibration)
    if faults:
        buses[0] = rt.inject_faults(faults, embedded=True)   # it owns ecu_bus: shut down with it
    # Lock-step: the ECU is served cooperatively from the plant's thread (no thread
    # hand-offs per tick, same frames on the same bus). Real time: its own thread.
    th = None
    pump = None
    if cfg.mode == "lockstep":
        pump = rt.pump
        if attacker is not None:
            def pump():
                # The attacker first: it sees the plant's SIM_Sync(k) and injects before the ECU answers it.
                attacker.pump()
                rt.pump()
    else:
        th = threading.Thread(target=rt.run_realtime, kwargs={"rt": False}, name="ecu", daemon=True)
        th.start()
        if attacker is not None:
            attacker.start()
    mlog.event("run-start", cycle=cycle.name, strategy=cfg.strategy, mode=cfg.mode)

    try:
        try:
            with rig_progress.watch(mlog, cfg.mode, on_progress):
                res, master = drive(args, cycle, params, opts, codec, plant_bus, stop,
                                    lambda line: mlog.event("plant", line=line), pump=pump, faults=faults,
                                    embedded=True, secoc=plant_secoc)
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
            if attacker is not None:
                attacker.stop()
                mlog.event("attack-report", **attacker.report())
        rep = report_dict(res, master, describe(bus_cfg, plant_bus), cfg.mode)
        if stop.is_set():
            rep["stopped_early"] = True
        s = rt.summary
        sup = rt.assembler.supervisor
        ecu_summary = {"rejected": sup.counts() if sup else {}, "foreign": s.foreign if s else 0,
                       "rejected_sync": s.rejected_sync if s else 0,
                       "secoc": ecu_secoc.report() if ecu_secoc is not None else None}
        mlog.event("rejected", **node_rejections(ecu_summary, rep))
    finally:
        mlog.event("run-end", stopped_early=stop.is_set())
        mlog.close()
        for b in buses:
            b.shutdown()
    if attacker is not None:
        rep["attacker"] = attacker.report()
    if s is not None:
        rep["ecu_steps"] = s.steps
        rep["ecu_tx_by_id"] = {hex(k): v for k, v in s.tx_by_id.items()}
        rep["ecu_tx_frames"] = sum(s.tx_by_id.values())
        rep["ecu_rejected"] = ecu_summary["rejected"]
        rep["ecu_foreign_frames"] = s.foreign
        rep["ecu_rejected_sync"] = s.rejected_sync
        if ecu_secoc is not None:
            rep["ecu_secoc"] = ecu_secoc.report()
        rep["ecu_send_retries"] = rt.send_stats.retries
        rep["ecu_send_errors"] = dict(rt.send_stats.errors)
        rep["ecu_rx_errors"] = dict(rt.rx_errors)
        if isinstance(rt.bus, FaultyBus):
            rep["ecu_faults"] = rt.bus.stats.as_dict()
        if cfg.mode == "realtime":
            t = s.timing()
            rep.update({f"ecu_{k}": v for k, v in t.items()})
            rep["ecu_overruns"] = s.overruns
    return finish(rep, mlog, cfg, "embedded")



def _xcp_slave(em: EnergyManager, cfg: RigConfig, bus_cfg: dict[str, Any], say) -> XcpSlave:
    """The ECU's XCP slave: the --keys file's XCP key (the development one only where no file is given,
    on a virtual bus: load_xcp_key's rule), CAN FD DTOs where the bus was named with --fd."""
    return ecu_slave(em, load_xcp_key(cfg.keys, cfg.bus), log=lambda s: say(f"ecu: xcp: {s}"),
                     bitrate=int(bus_cfg.get("bitrate") or 500_000), fd=bool(bus_cfg.get("fd")),
                     data_bitrate=bus_cfg.get("data_bitrate"))


def _cal_namespace(cal_args: list[str]) -> dict[str, str]:
    return {cal_args[i]: cal_args[i + 1] for i in range(0, len(cal_args) - 1, 2)}

