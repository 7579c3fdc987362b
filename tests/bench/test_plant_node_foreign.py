"""The plant's node takes only the EM's classic, authenticated frames; a forged lock-step frame is named and stops nothing."""

from __future__ import annotations

import threading
import time

import can
import pytest

from dbc.bus.keys import session_pair
from dbc.codec import default_codec
from dbc.lockstep import FLAG_STOP, sync_data
from firmware_py.core.calibration import load_calibration
from firmware_py.core.energy_manager import EnergyManager
from firmware_py.runtime import EcuRuntime
from vehicle_sim.driving.cycles import get_cycle
from vehicle_sim.loop.runner import run_offline
from vehicle_sim.node.can_node import LockstepMaster, PlantPort
from vehicle_sim.plant.model import PlantOptions
from vehicle_sim.plant.parameters import load_params


def _cmd_frame(codec, rear_nm: float, counter: int, ecu=None) -> bytes:
    m = codec["EM_TorqueCmd"]
    data = m.encode({"torque_cmd_front_nm": 0.0, "torque_cmd_rear_nm": rear_nm, "front_clutch_close": 0,
                     "sync_request": 0}, counter)
    return ecu.sign(m, data) if ecu is not None else data


@pytest.mark.parametrize("kind", ["extended", "error", "remote", "fd"])
def test_a_valid_torque_command_in_a_foreign_frame_kind_is_ignored(kind):
    codec = default_codec()
    plant, ecu = session_pair(codec)
    port = PlantPort(codec, bus=None, secoc=plant)
    fid = codec["EM_TorqueCmd"].frame_id
    port.handle(can.Message(arbitration_id=fid, data=_cmd_frame(codec, 12.0, 0, ecu), is_extended_id=False))
    assert port.commands.torque_rear_nm == pytest.approx(12.0, abs=0.1)
    flags = {"extended": dict(is_extended_id=True), "error": dict(is_error_frame=True, is_extended_id=False),
             "remote": dict(is_remote_frame=True, is_extended_id=False), "fd": dict(is_fd=True, is_extended_id=False)}
    port.handle(can.Message(arbitration_id=fid, data=_cmd_frame(codec, 210.0, 1, ecu), **flags[kind]))  # even signed
    assert port.commands.torque_rear_nm == pytest.approx(12.0, abs=0.1)  # still the EM's
    assert port.stats.foreign == 1
    # and the next genuine frame is still taken: the foreign one did not move the freshness
    port.handle(can.Message(arbitration_id=fid, data=_cmd_frame(codec, 20.0, 1, ecu), is_extended_id=False))
    assert port.commands.torque_rear_nm == pytest.approx(20.0, abs=0.1)
    assert port.cmd_e2e.rejected == {}  # the foreign frame was not even verified


def test_a_forged_stop_does_not_end_the_run_and_is_named():
    codec = default_codec()
    ch = f"forge-{time.monotonic_ns()}"
    ecu_bus, plant_bus, forger = (can.Bus(interface="virtual", channel=ch) for _ in range(3))
    rt = EcuRuntime(EnergyManager(load_calibration(), "BM13"), codec, ecu_bus)
    th = threading.Thread(target=rt.run_lockstep, kwargs={"exit_on_stop": True}, daemon=True)
    th.start()
    holder = {}

    def make(plant):
        holder["m"] = LockstepMaster(codec, plant_bus, ack_timeout_s=0.3)
        return holder["m"]

    def on_step(k, state):
        if k == 50:  # a third node sends STOP for the coming tick
            forger.send(can.Message(arbitration_id=codec["SIM_Sync"].frame_id,
                                    data=sync_data(codec, k + 1, FLAG_STOP), is_extended_id=False))

    try:
        res = run_offline(get_cycle("nedc").truncated(2.0), make, load_params(), PlantOptions(), on_step=on_step)
        assert holder["m"].tick == 201 and res.metrics["duration_s"] == pytest.approx(2.0)
        assert holder["m"].port.stats.foreign_syncs == [(51, FLAG_STOP)]  # named by the plant
        assert rt.summary.rejected_sync == 1 and rt.secoc.rejected == {"SIM_Sync": {"bad_mac": 1}}
        assert holder["m"].port.stats.retries == 0
    finally:
        rt.stop_event.set()
        th.join(timeout=5)
        for b in (ecu_bus, plant_bus, forger):
            b.shutdown()
