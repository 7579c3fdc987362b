"""Freshness sessions across restarts, with both nodes' real code on python-can's virtual bus.

A restarted ECU has no session: it drops the plant's authenticated frames and
asks for a new session; the plant gives one only when it has heard nothing
valid from the ECU for a while, and the commands come back. Frames recorded
in the first session are worthless in the second."""

from __future__ import annotations

import threading
import time

import can

from dbc.codec import default_codec
from firmware_py.core.calibration import load_calibration
from firmware_py.core.energy_manager import EnergyManager
from firmware_py.runtime import EcuRuntime
from vehicle_sim.driving.cycles import get_cycle
from vehicle_sim.loop.runner import run_offline
from vehicle_sim.node.can_node import RealtimeMaster
from vehicle_sim.plant.model import PlantOptions
from vehicle_sim.plant.parameters import load_params

CODEC = default_codec()


def _ecu(bus) -> tuple[EcuRuntime, threading.Thread]:
    rt = EcuRuntime(EnergyManager(load_calibration(), "BM13"), CODEC, bus)
    th = threading.Thread(target=rt.run_realtime, kwargs={"rt": False}, daemon=True)
    th.start()
    return rt, th


def test_a_restarted_ecu_gets_a_new_session_and_the_old_sessions_frames_are_refused():
    ch = f"restart-{time.monotonic_ns()}"
    plant_bus, ecu_bus1, ecu_bus2, spy = (can.Bus(interface="virtual", channel=ch) for _ in range(4))
    cmd_id = CODEC["EM_TorqueCmd"].frame_id
    holder: dict = {}
    ecu1, th1 = _ecu(ecu_bus1)
    restarted: dict = {}

    def make(plant):
        holder["m"] = RealtimeMaster(CODEC, plant_bus)
        return holder["m"]

    def on_step(k, state):
        if k == 300:  # 3 s: the ECU dies; a new one starts at once
            ecu1.stop_event.set()
            th1.join(timeout=5)
            restarted["rt"], restarted["th"] = _ecu(ecu_bus2)

    old_cmds = []
    try:
        res = run_offline(get_cycle("nedc").truncated(8.0), make, load_params(), PlantOptions(), on_step=on_step)
        while (msg := spy.recv(timeout=0.0)) is not None:
            if msg.arbitration_id == cmd_id and len(old_cmds) < 50:
                old_cmds.append(bytes(msg.data))  # the first session's commands, as an attacker records them
    finally:
        ecu1.stop_event.set()
        if "rt" in restarted:
            restarted["rt"].stop_event.set()
            restarted["th"].join(timeout=5)
        for b in (plant_bus, ecu_bus1, ecu_bus2, spy):
            b.shutdown()
    port = holder["m"].port
    ecu2 = restarted["rt"]
    assert port.secoc.sessions == 2 and ecu2.secoc.sessions == 1 and ecu2.secoc.session == port.secoc.session
    assert ecu2.secoc.rejected.get("VEH_Pedals", {}).get("no_session", 0) > 0  # it dropped frames until then
    assert res.metrics["duration_s"] > 7.9
    assert port.last_cmd_tick is not None and port.last_cmd_tick >= 790  # commands came back and stayed
    cmd = CODEC["EM_TorqueCmd"]
    assert old_cmds and {port.secoc.verify(cmd, f) for f in old_cmds} == {"bad_mac"}
