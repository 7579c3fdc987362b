"""The receive paths of both nodes and the recorder, fuzzed: arbitrary ids, lengths and bytes.

Whatever arrives, nothing raises; a frame that does not pass its checks changes
nothing and is counted; a frame that is taken in passed every check.
"""

import math

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dbc.codec import default_codec
from dbc.lockstep import read_ack, read_sync
from firmware_py.can_io import InputAssembler
from firmware_py.core.calibration import load_calibration
from firmware_py.core.energy_manager import EnergyManager
from firmware_py.runtime import EcuRuntime

CODEC = default_codec()
CAL = load_calibration()
IDS = [m.frame_id for m in CODEC.messages]
# A DBC id (most of the time) or any standard id; any length a classic frame can have, and longer.
frame_ids = st.one_of(st.sampled_from(IDS), st.integers(0, 0x7FF))
payloads = st.one_of(st.binary(min_size=0, max_size=8), st.binary(min_size=9, max_size=64))
FUZZ = settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@pytest.mark.parametrize("m", CODEC.messages, ids=[m.name for m in CODEC.messages])
@given(data=st.binary(min_size=0, max_size=16))
@settings(max_examples=150, deadline=None)
def test_every_message_checks_and_decodes_arbitrary_bytes_without_raising(m, data):
    why = m.check(data)
    if len(data) != m.length:
        assert why == "length"
    if why is None:
        dec = m.decode(data)
        assert set(m.signal_names) <= set(dec)


@given(fid=frame_ids, data=payloads, now=st.floats(0.0, 1e4))
@FUZZ
def test_ecu_inputs_change_only_on_a_frame_that_passes_every_check(fid, data, now):
    asm = InputAssembler(CODEC, CAL.ecu.supervision)
    before = dict(asm.values)
    taken = asm.update(fid, data, now) if asm.accepts(fid) else False
    inp = asm.inputs(now)  # never raises, whatever came
    if taken:
        m = CODEC.by_id[fid]
        assert m.check(data) is None
        plaus = CAL.ecu.supervision.plausible
        for name in asm.supervisor.by_id[fid].signals:
            v = asm.values[name]
            assert not (isinstance(v, float) and math.isnan(v))
            if name in plaus:
                assert plaus[name][0] <= v <= plaus[name][1]
    else:
        assert asm.values == before
    assert isinstance(inp.supervision_mode, int)


@pytest.fixture(scope="module")
def runtime():
    bus = can.Bus(interface="virtual", channel="fuzz-ecu")
    rt = EcuRuntime(EnergyManager(CAL, "BM13"), CODEC, bus)
    rt._begin_lockstep(exit_on_stop=False)
    yield rt
    bus.shutdown()


@given(frames=st.lists(st.tuples(frame_ids, payloads, st.booleans(), st.booleans()), min_size=1, max_size=30))
@FUZZ
def test_the_ecu_runtime_takes_any_traffic_in_lockstep(runtime, frames):
    """Through the ECU process's own path (handle_lockstep), sync id included: a damaged or
    foreign frame on the sync id is not a tick, and nothing raises."""
    s = runtime.summary
    steps, rejected = s.steps, s.rejected_sync
    sync_id = CODEC["SIM_Sync"].frame_id
    valid_ticks = 0
    for fid, data, ext, rtr in frames:
        msg = can.Message(arbitration_id=fid, data=data[:8], is_extended_id=ext, is_remote_frame=rtr,
                          dlc=min(len(data), 8))
        if fid == sync_id and not ext and not rtr:
            got = read_sync(CODEC, bytes(msg.data))
            valid_ticks += got is not None
        runtime.handle_lockstep(msg)
    # Only a frame that passes the sync's CRC can step the ECU.
    assert s.steps - steps <= valid_ticks
    assert s.rejected_sync >= rejected


@given(data=payloads)
@settings(max_examples=300, deadline=None)
def test_lockstep_frames_with_arbitrary_bytes_are_read_or_refused(data):
    for read in (read_sync, read_ack):
        got = read(CODEC, data)
        assert got is None or (isinstance(got[0], int) and isinstance(got[1], int))


@given(frames=st.lists(st.tuples(frame_ids, payloads), min_size=1, max_size=30))
@FUZZ
def test_the_plant_takes_any_traffic(frames):
    from vehicle_sim.node.can_node import PlantPort

    bus = can.Bus(interface="virtual", channel="fuzz-plant")
    try:
        port = PlantPort(CODEC, bus)
        cmd, status = CODEC["EM_TorqueCmd"], CODEC["EM_Status"]
        before = port.commands
        taken_cmd = taken_status = False
        for fid, data in frames:
            port.handle(can.Message(arbitration_id=fid, data=data[:8], is_extended_id=False, dlc=min(len(data), 8)))
            taken_cmd |= fid == cmd.frame_id and cmd.check(data[:8]) is None
            taken_status |= fid == status.frame_id and status.check(data[:8]) is None
        c = port.commands
        assert all(math.isfinite(x) for x in (c.torque_front_nm, c.torque_rear_nm))
        if not taken_cmd:
            assert (c.torque_front_nm, c.torque_rear_nm) == (before.torque_front_nm, before.torque_rear_nm)
        if not taken_status:
            assert (c.u_f, c.torque_demand_nm) == (before.u_f, before.torque_demand_nm)
    finally:
        bus.shutdown()


@given(frames=st.lists(st.tuples(frame_ids, payloads, st.booleans()), min_size=1, max_size=20))
@settings(max_examples=60, deadline=None)
def test_the_recorder_writes_any_traffic(tmp_path_factory, frames):
    from vehicle_sim.bench.logs.mcap_reader import ReadReport, iter_frames
    from vehicle_sim.bench.logs.mcap_writer import McapLog

    path = tmp_path_factory.mktemp("fuzz") / "f.mcap"
    log = McapLog(path, CODEC)
    for i, (fid, data, err) in enumerate(frames):
        log.frame(1_000_000_000 + i, fid, data, is_error=err)
    log.close()
    assert log.failed is None
    rr = ReadReport()
    got = [(fid, data) for _, fid, data, _ in iter_frames(path, rr)]
    assert not rr.truncated and got == [(fid, bytes(data)) for fid, data, _ in frames]
