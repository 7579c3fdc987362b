"""A babbling node on the bus: acceptance filters, a lock-step that rides out lost frames, and a
bounded MAC budget for forged frames on authenticated ids (docs/robustness.md, "A babbling node")."""

from __future__ import annotations

import json
import random
import subprocess
import sys
import threading
import time

import can
import pytest

from dbc.bus.filters import node_filters
from dbc.bus.opening import open_bus
from dbc.codec import default_codec
from dbc.lockstep import FLAG_RETRY, read_sync, sync_data
from firmware_py.can_io import CMAC_FAR, CMAC_NEAR, receive_ids
from tests.bench.forged_inputs import forged_e2e_inputs, inputs_off_the_calm_run, refused_past_crc
from tests.netns import NETNS, NETNS_WHY, netns_ok
from vehicle_sim.node.can_node import plant_receive_ids


def _vbus(ch: str, consumes=None):
    return open_bus({"interface": "virtual", "channel": ch}, consumes=consumes)


def test_the_filters_are_the_dbc_receive_lists_and_a_users_filter_narrows_them():
    codec = default_codec()
    ecu = receive_ids(codec)
    assert codec["SIM_Sync"].frame_id in ecu and codec["SIM_FvSync"].frame_id in ecu and codec["VEH_Pedals"].frame_id in ecu
    assert codec["XCP_Cmd"].frame_id not in ecu and codec["XCP_Cmd"].frame_id in receive_ids(codec, xcp=True)
    assert not ecu & {m.frame_id for m in codec.messages if "EM" in m.senders}  # never its own frames
    plant = plant_receive_ids(codec)
    assert {codec[n].frame_id for n in ("EM_Ack", "EM_TorqueCmd", "EM_Status", "EM_FvSync", "SIM_Sync")} <= plant
    assert codec["VEH_Pedals"].frame_id not in plant   # received by the ESP, but sent by the plant itself
    # a user's --filter 100:7FC: of the node's ids those it passes; an inverted one (100~7FC) the others
    assert node_filters([0x10, 0x100, 0x101], [{"can_id": 0x100, "can_mask": 0x7FC}]) == [
        {"can_id": 0x100, "can_mask": 0x7FF, "extended": False}, {"can_id": 0x101, "can_mask": 0x7FF, "extended": False}]
    assert [f["can_id"] for f in node_filters([0x10, 0x100], [{"can_id": 0x100 | 0x20000000, "can_mask": 0x7FC}])] == [0x10]
    nothing = node_filters([0x10], [{"can_id": 0x300, "can_mask": 0x7FF}])  # filtered away: not "everything"
    assert nothing[0]["extended"] is True


def test_a_filtered_node_hears_only_its_ids_on_a_real_bus():
    codec = default_codec()
    ch = f"filt-{time.monotonic_ns()}"
    ecu, babbler = _vbus(ch, receive_ids(codec)), _vbus(ch)
    try:
        rng = random.Random(3)
        sent_mine = 0
        for _ in range(2000):
            fid = rng.randrange(0x800)
            babbler.send(can.Message(arbitration_id=fid, data=rng.randbytes(8), is_extended_id=False))
            sent_mine += fid in receive_ids(codec)
        babbler.send(can.Message(arbitration_id=codec["SIM_Sync"].frame_id, data=bytes(8), is_extended_id=True))
        got = []
        while (m := ecu.recv(0.05)) is not None:
            got.append(m)
        assert len(got) == sent_mine and all(m.arbitration_id in receive_ids(codec) and not m.is_extended_id for m in got)
    finally:
        ecu.shutdown()
        babbler.shutdown()


class LossyBus(can.BusABC):
    """A real virtual bus whose sends lose chosen frames (a full receive queue elsewhere)."""

    def __init__(self, channel: str, drop) -> None:
        self._bus = _vbus(channel)
        self.drop = drop
        super().__init__(channel=channel)

    def send(self, msg, timeout=None) -> None:
        if not self.drop(msg):
            self._bus.send(msg, timeout)

    def _recv_internal(self, timeout):
        return self._bus.recv(timeout), False

    def shutdown(self) -> None:
        self._bus.shutdown()
        super().shutdown()


def _drive(drop_plant, seconds: float = 2.0, stall_s: float = 10.0):
    """Lock-step over a virtual bus, the plant's sends going through ``drop_plant``: (result, master, ECU)."""
    from firmware_py.core.calibration import load_calibration
    from firmware_py.core.energy_manager import EnergyManager
    from firmware_py.runtime import EcuRuntime
    from vehicle_sim.driving.cycles import get_cycle
    from vehicle_sim.loop.runner import run_offline
    from vehicle_sim.node.can_node import LockstepMaster
    from vehicle_sim.plant.model import PlantOptions
    from vehicle_sim.plant.parameters import load_params

    codec = default_codec()
    ch = f"ride-{time.monotonic_ns()}"
    ecu_bus, plant_bus = _vbus(ch, receive_ids(codec)), LossyBus(ch, drop_plant)
    states: list = []
    rt = EcuRuntime(EnergyManager(load_calibration(), "BM13"), codec, ecu_bus, state_sink=lambda s: states.append(
        (s.tick, s.outputs)))
    th = threading.Thread(target=rt.run_lockstep, kwargs={"exit_on_stop": True}, daemon=True)
    th.start()
    holder = {}

    def make(plant):
        holder["m"] = LockstepMaster(codec, plant_bus, ack_timeout_s=0.5, stall_s=stall_s)
        return holder["m"]

    try:
        res = run_offline(get_cycle("nedc").truncated(seconds), make, load_params(), PlantOptions())
    finally:
        rt.stop_event.set()
        th.join(timeout=5)
        ecu_bus.shutdown()
        plant_bus.shutdown()
    return res, holder["m"], rt, states


def test_a_sync_lost_three_times_is_ridden_out_and_the_tick_stepped_once():
    codec = default_codec()
    sync_id, lost = codec["SIM_Sync"].frame_id, []

    def drop(msg) -> bool:
        if msg.arbitration_id == sync_id and (read_sync(codec, bytes(msg.data)) or (0,))[0] == 120 and len(lost) < 3:
            lost.append(read_sync(codec, bytes(msg.data))[1])
            return True
        return False

    t0 = time.monotonic()
    res, master, rt, states = _drive(drop)
    st = master.port.stats
    assert lost == [0, FLAG_RETRY, FLAG_RETRY]
    assert st.retries == 3 and st.retried_ticks == 1 and 0.25 + 0.5 + 0.5 <= st.longest_wait_s < 3.0
    assert rt.summary.steps == res.series["t"].size and rt.summary.duplicates == 0  # the tick stepped once
    # the same run without the loss: every step's outputs identical, the retried tick's too
    ref, _, _, ref_states = _drive(lambda msg: False)
    assert [s[0] for s in states] == [s[0] for s in ref_states] and [s[1] for s in states] == [s[1] for s in ref_states]
    assert res.metrics["energy_kwh"] == ref.metrics["energy_kwh"]
    assert time.monotonic() - t0 < 15


def test_a_run_that_really_stops_says_what_was_seen_not_a_guess():
    from vehicle_sim.node.can_node import LockstepError

    codec = default_codec()
    ack_id = codec["EM_Ack"].frame_id

    class Forger(LossyBus):
        """The plant's bus: from tick 50 on, every SIM_Sync goes nowhere; a forged EM_Ack goes out with it."""

        def send(self, msg, timeout=None) -> None:
            got = read_sync(codec, bytes(msg.data)) if msg.arbitration_id == codec["SIM_Sync"].frame_id else None
            if got is not None and 50 <= got[0] < 0xFFFFFF:
                self.forger.send(can.Message(arbitration_id=ack_id, data=bytes(8), is_extended_id=False))
                return
            self._bus.send(msg, timeout)

    def drop(msg) -> bool:
        return False

    t0 = time.monotonic()
    with pytest.raises(LockstepError) as ei:
        from firmware_py.core.calibration import load_calibration
        from firmware_py.core.energy_manager import EnergyManager
        from firmware_py.runtime import EcuRuntime
        from vehicle_sim.driving.cycles import get_cycle
        from vehicle_sim.loop.runner import run_offline
        from vehicle_sim.node.can_node import LockstepMaster
        from vehicle_sim.plant.model import PlantOptions
        from vehicle_sim.plant.parameters import load_params

        ch = f"stop-{time.monotonic_ns()}"
        ecu_bus, plant_bus = _vbus(ch, receive_ids(codec)), Forger(ch, drop)
        plant_bus.forger = _vbus(ch)
        rt = EcuRuntime(EnergyManager(load_calibration(), "BM13"), codec, ecu_bus)
        th = threading.Thread(target=rt.run_lockstep, kwargs={"exit_on_stop": True}, daemon=True)
        th.start()
        try:
            run_offline(get_cycle("nedc").truncated(2.0), lambda p: LockstepMaster(codec, plant_bus, 0.3, stall_s=1.5),
                        load_params(), PlantOptions())
        finally:
            rt.stop_event.set()
            th.join(timeout=5)
            for b in (ecu_bus, plant_bus, plant_bus.forger):
                b.shutdown()
    text = str(ei.value)
    assert "tick 50 " in text and "in 1.5 s and " in text and " retries" in text, text
    assert "on EM_Ack (0x11)" in text and "pacing" not in text, text
    assert time.monotonic() - t0 < 10


def test_a_flood_of_forged_syncs_costs_a_bounded_number_of_macs_and_the_real_sync_still_steps():
    from firmware_py.core.calibration import load_calibration
    from firmware_py.core.energy_manager import EnergyManager
    from firmware_py.runtime import EcuRuntime
    from vehicle_sim.node.can_node import PlantPort

    codec = default_codec()
    ch = f"mac-{time.monotonic_ns()}"
    ecu_bus, plant_bus = _vbus(ch, receive_ids(codec)), _vbus(ch, plant_receive_ids(codec))
    try:
        rt = EcuRuntime(EnergyManager(load_calibration(), "BM13"), codec, ecu_bus)
        port = PlantPort(codec, plant_bus)
        port.start_session()
        deadline = time.monotonic() + 5
        while port.secoc.starting and time.monotonic() < deadline:  # the handshake, both ends served here
            rt.pump()
            while (m := plant_bus.recv(0.01)) is not None:
                port.handle(m)
        rt.pump()
        assert rt.secoc.session is not None
        macs = {"n": 0}
        tag = rt.secoc._mac["SIM"].tag

        def counting(b: bytes) -> bytes:
            macs["n"] += 1
            return tag(b)

        class Counting:
            pass

        wrapped = Counting()
        wrapped.tag = counting  # type: ignore[attr-defined]
        rt.secoc._mac["SIM"] = wrapped
        rng = random.Random(5)
        sync_id = codec["SIM_Sync"].frame_id
        t0 = time.monotonic()
        for _ in range(1000):  # a flood of forged SIM_Sync (random payloads) while the ECU waits for tick 0 ...
            rt.handle_lockstep(can.Message(arbitration_id=sync_id, data=rng.randbytes(8), is_extended_id=False))
        windows = int((time.monotonic() - t0) / 0.010) + 1  # the budget is per tick and per 10 ms of waiting
        assert macs["n"] <= windows * (CMAC_NEAR + CMAC_FAR) * 6, (macs, windows)
        assert sum(rt.cmac_budget.dropped.values()) >= 1000 - windows * (CMAC_NEAR + CMAC_FAR)
        assert rt.summary.steps == 0   # none of them was a tick
        # ... and the plant's own sync of the tick, in the next 10 ms, is verified and stepped
        time.sleep(0.011)
        rt.handle_lockstep(can.Message(arbitration_id=sync_id, data=sync_data(codec, 0, 0, port.secoc),
                                       is_extended_id=False))
        assert rt.summary.steps == 1 and rt.last_tick == 0
    finally:
        ecu_bus.shutdown()
        plant_bus.shutdown()


@pytest.mark.slow
@pytest.mark.skipif(not netns_ok(), reason=NETNS_WHY)
@pytest.mark.parametrize("ids", ["random", "rig"])
def test_two_processes_ride_out_a_2khz_babbler_over_udp_multicast(tmp_path, root, ids):
    """opener run in lock-step beside scripts/babble.py at 2 kHz, in a private network namespace:
    random ids, lengths and data (cangen -I r -L r -D r), or only the rig's own ids with random
    payloads - frames the acceptance filters let through, one in 256 of which passes an E2E CRC,
    forged SIM_Syncs and acks among them. The run completes with the same steps, drives as the same
    run without the flood (energy within 0.1 %) unless a node's queue lost a genuine frame - a forged
    frame that passes E2E is refused by the lock-step's per-tick arbitration (tests/bench/forged_inputs.py)
    - and its log replays identical: the recorder and replay take ticks, acks and counters only from
    frames that verify (vehicle_sim.bench.logs.authenticity)."""
    from vehicle_sim.bench.logs.replay import replay_lockstep

    pytest.importorskip("msgpack")
    group = "239.74.163.9"
    run = (f"{sys.executable} -m vehicle_sim.commands run --no-reference --cycle hwfet --duration 4 --strategy BM13 "
           f"-i udp_multicast -c {group} --json --log")
    script = (f"{sys.executable} scripts/babble.py -i udp_multicast -c {group} --rate 2000 --ids {ids} >/dev/null & "
              f"B=$!; {run} {tmp_path / 'flood.mcap'} > {tmp_path / 'flood.json'}; rc=$?; kill $B; wait $B; "
              f"{run} {tmp_path / 'calm.mcap'} > {tmp_path / 'calm.json'} && exit $rc")
    p = subprocess.run(["unshare", "-n", "sh", "-c", NETNS, "sh", "sh", "-c", script], capture_output=True, text=True,
                       timeout=400, cwd=root)
    assert p.returncode == 0, p.stderr[-2000:]
    flood, calm = (json.loads((tmp_path / f"{n}.json").read_text()) for n in ("flood", "calm"))
    assert calm["energy_kwh"] > 0 and flood["ecu_steps"] == calm["ecu_steps"]   # HWFET drives from its start
    node_drops = (flood.get("ecu_rx_queue_drops") or 0) + (flood.get("plant_rx_queue_drops") or 0)
    forged = forged_e2e_inputs(tmp_path / "flood.mcap", flood)
    print(f"\nudp_multicast, 2 kHz babbler ({ids} ids): energy {flood['energy_kwh']:.7f} vs {calm['energy_kwh']:.7f} "
          f"kWh; frames the nodes' queues dropped {node_drops}; frames on the ECU's E2E-only input ids passing "
          f"their check that the plant did not send {forged}, refused past their CRC {refused_past_crc(flood)}")
    if node_drops == 0:
        # no forged value taken: every input frame the ECU took is the calm run's of that tick
        assert inputs_off_the_calm_run(tmp_path / "flood.mcap", tmp_path / "calm.mcap") == []
        assert flood["energy_kwh"] == pytest.approx(calm["energy_kwh"], rel=0.001)
    # else: a genuine frame was lost at a full queue (a flood on a node's own ids cannot be filtered
    # out), and a forged frame may have stood in for it: the drive may differ, as an ECU's on a real
    # bus would; the replay below shows the ECU did exactly what its log says.
    if ids == "random":
        assert flood["ecu_foreign_frames"] == 0   # nothing off its ids reached the ECU's code
    assert flood["recorded_frames"] > flood["plant_tx_frames"] + flood["ecu_tx_frames"]   # the babbler's are in it
    cmp, _ = replay_lockstep(tmp_path / "flood.mcap")
    lack = cmp.completeness
    assert cmp.compared > 0 and cmp.identical > 0, (cmp.result, cmp.first, cmp.left_out)
    if ids == "random":
        # Off the rig's ids: nothing the filters let through, so the log holds every frame of the
        # rig, unless the recorder's own queue overflowed with the flood it listens to (the gate paces
        # only the rig's frames) - then replay must say INCOMPLETE, never a silent mismatch.
        if lack is not None and lack.kernel_drops > 0:
            assert cmp.incomplete, (cmp.result, cmp.first, lack.line())
        else:
            assert cmp.ok and cmp.identical == cmp.compared, (cmp.result, cmp.first, cmp.left_out)
    else:
        # Identical, or INCOMPLETE saying what it lacks: frames the recorder's queue dropped, and
        # forgeries that pass the E2E CRC and read as counter gaps (one CI run: 5 ticks, every one of
        # the 858 compared frames identical); ECU frames that differ only where the recorder lost some
        # of their inputs - never a mismatch the log does not explain.
        assert cmp.ok or cmp.incomplete, (cmp.result, cmp.first)
        assert cmp.differing == cmp.missing == 0 or (lack is not None and lack.kernel_drops > 0), (
            cmp.result, cmp.first, lack.line() if lack else None)
    if ids == "rig":
        assert cmp.left_out.get("sync_forged", 0) > 0   # forged syncs were in the log, and taken for none
