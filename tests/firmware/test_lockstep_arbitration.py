"""The lock-step's per-tick arbitration of E2E-only inputs (firmware_py.can_io.InputAssembler).

E2E (CRC-8, a 4-bit alive counter) cannot tell a node that sends from the sender: a forged frame
that passes the CRC (one random payload in 256, or every frame of a node that knows the matrix)
with a counter the receiver accepts would be taken on arrival, and one that moves or resyncs the
counter makes the next frame pass or fail. In lock-step the plant sends a message once in each
tick it is due in (dbc.lockstep.period_ticks), so the ECU judges a tick's frames of one id
together at its SIM_Sync: none taken where two pass the CRC and differ, none outside the schedule.
Where a tick holds at most one such frame, it is taken exactly as on arrival.
"""

from __future__ import annotations

import random
import tracemalloc

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dbc.codec import default_codec
from dbc.common.units import TICK_S
from firmware_py.can_io import MAX_TICK_FRAMES, InputAssembler
from firmware_py.core.calibration import load_calibration
from firmware_py.core.energy_manager import EnergyManager

CODEC = default_codec()
DYN = CODEC["VEH_Dynamics"]          # 10 ms
TEMPS = CODEC["INV_F_Temps"]         # 100 ms


SUPERVISION = EnergyManager(load_calibration(), "BM13").sup   # the ECU's own supervision calibration


def _assembler() -> InputAssembler:
    return InputAssembler(CODEC, SUPERVISION)


def _dyn(speed: float, counter: int) -> bytes:
    return DYN.encode({"vehicle_speed_kmh": speed, "road_grade_pct": 0.0, "ambient_c": 20.0}, counter & 0xF)


def _tick(a: InputAssembler, tick: int, frames: list[tuple[int, bytes]]) -> bool:
    for fid, data in frames:
        assert a.hold(fid, data)
    return a.take_tick(tick, tick * TICK_S)


def _rejected(a: InputAssembler, m) -> dict[str, int]:
    assert a.supervisor is not None
    return a.supervisor.by_id[m.frame_id].e2e.rejected


@pytest.mark.parametrize("forged_first", [False, True])
def test_a_forged_frame_that_passes_e2e_beside_the_genuine_one_moves_no_input(forged_first):
    a = _assembler()
    for k in range(3):
        _tick(a, k, [(DYN.frame_id, _dyn(50.0, k))])
    assert a.values["vehicle_speed_kmh"] == pytest.approx(50.0)
    genuine, forged = _dyn(51.0, 3), _dyn(200.0, 3)       # both pass the CRC, both the next counter
    frames = [(DYN.frame_id, forged), (DYN.frame_id, genuine)] if forged_first else \
        [(DYN.frame_id, genuine), (DYN.frame_id, forged)]
    assert not _tick(a, 3, frames)
    assert a.values["vehicle_speed_kmh"] == pytest.approx(50.0)     # the last value, held
    assert _rejected(a, DYN) == {"conflict": 2}
    # the counter stayed where the tick began: the next genuine frame (two on) is taken
    assert _tick(a, 4, [(DYN.frame_id, _dyn(52.0, 4))])
    assert a.values["vehicle_speed_kmh"] == pytest.approx(52.0)


def test_a_forged_frame_with_a_counter_further_on_conflicts_too():
    a = _assembler()
    _tick(a, 0, [(DYN.frame_id, _dyn(50.0, 0))])
    # genuine 1, forged 3: on arrival both would pass (the forged one as "one frame lost")
    assert not _tick(a, 1, [(DYN.frame_id, _dyn(50.5, 1)), (DYN.frame_id, _dyn(200.0, 3))])
    assert a.values["vehicle_speed_kmh"] == pytest.approx(50.0)


@pytest.mark.parametrize("order", ["forged g+3 after the genuine frame", "forged g+5, g+6 before it"])
def test_a_forger_that_moves_the_counter_takes_no_tick(order):
    """Orders an adversary review found: judged against the counter the tick began with, only the
    genuine frame passes; taken in order, it (or the first forged frame's resync) moves the counter
    so that the forged frame passes next, and from then on the genuine one is the jump."""
    a = _assembler()
    for k in range(3):
        _tick(a, k, [(DYN.frame_id, _dyn(50.0, k))])
    for k in range(3, 15):
        genuine = (DYN.frame_id, _dyn(50.0, k))
        if order.startswith("forged g+3"):
            frames = [genuine, (DYN.frame_id, _dyn(200.0, k + 3))]
        else:
            frames = [(DYN.frame_id, _dyn(200.0, k + 5)), (DYN.frame_id, _dyn(200.0, k + 6)), genuine]
        _tick(a, k, frames)
        assert a.values["vehicle_speed_kmh"] == pytest.approx(50.0), k
    assert set(_rejected(a, DYN)) == {"conflict"}


def test_a_slow_message_outside_its_schedule_is_refused_and_taken_in_its_tick():
    a = _assembler()
    temps = TEMPS.encode({"front_stator_c": 300.0, "front_rotor_c": 300.0}, 1)
    before = a.values["front_stator_c"]
    assert not _tick(a, 5, [(TEMPS.frame_id, temps)])        # 100 ms: due at ticks 0, 10, 20, ...
    assert a.values["front_stator_c"] == before
    assert _rejected(a, TEMPS) == {"off_schedule": 1}
    assert _tick(a, 10, [(TEMPS.frame_id, TEMPS.encode({"front_stator_c": 61.0, "front_rotor_c": 55.0}, 1))])
    assert a.values["front_stator_c"] == pytest.approx(61.0)


def test_a_refused_ticks_broken_frames_are_counted_as_on_arrival():
    """EM_Diag's rejected_crc and rejected_length count what they counted before: a frame that fails
    length or CRC is counted for that, also in a tick refused as a whole."""
    a = _assembler()
    temps = TEMPS.encode({"front_stator_c": 60.0, "front_rotor_c": 50.0}, 1)
    bad = bytes([temps[0] ^ 0xFF]) + temps[1:]
    _tick(a, 5, [(TEMPS.frame_id, temps), (TEMPS.frame_id, bad), (TEMPS.frame_id, temps[:2])])
    assert _rejected(a, TEMPS) == {"off_schedule": 1, "crc": 1, "length": 1}
    _tick(a, 0, [(DYN.frame_id, _dyn(50.0, 0))])
    d = _dyn(50.0, 1)
    _tick(a, 1, [(DYN.frame_id, d), (DYN.frame_id, _dyn(90.0, 1)), (DYN.frame_id, bytes([d[0] ^ 0xFF]) + d[1:])])
    assert _rejected(a, DYN) == {"conflict": 2, "crc": 1}
    assert a.supervisor is not None and a.supervisor.totals()["crc"] == 2


def test_a_flood_on_one_id_in_one_tick_is_bounded_and_taken_for_nothing():
    a = _assembler()
    _tick(a, 0, [(DYN.frame_id, _dyn(50.0, 0))])
    forged = [_dyn(200.0, i) for i in range(16)]
    tracemalloc.start()
    for i in range(100_000):
        a.hold(DYN.frame_id, forged[i & 15])
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert len(a._held[DYN.frame_id]) == MAX_TICK_FRAMES
    assert peak < 200_000, peak                               # not 100 000 frames' worth
    assert not a.take_tick(1, TICK_S)
    assert _rejected(a, DYN) == {"conflict": 100_000}
    assert a.values["vehicle_speed_kmh"] == pytest.approx(50.0)


def test_only_e2e_only_inputs_are_held():
    a = _assembler()
    for m in CODEC.messages:
        held = a.hold(m.frame_id, bytes(m.length))
        assert held == (a.accepts(m.frame_id) and m.protected and not m.secured), m.name
    assert {CODEC.by_id[fid].name for fid in a._held} == {
        "VEH_Dynamics", "INV_F_Status", "INV_R_Status", "INV_F_Temps", "INV_R_Temps", "BMS_Status", "BMS_Limits",
        "CLU_Status"}


# What a tick may hold on one id, at most one distinct frame that passes the CRC among it: the genuine
# frame, identical copies of it, frames with a broken CRC or short ones - or, alone, a frame whose
# counter repeats or jumps - as faults bring them. Then the tick is taken as on arrival, value for
# value, count for count.
_KINDS = st.lists(st.sampled_from(["genuine", "copy", "badcrc", "short", "repeat", "jump"]), max_size=4)


@settings(max_examples=100, deadline=None)
@given(st.lists(_KINDS, min_size=1, max_size=25), st.integers(0, 2 ** 32))
def test_a_tick_without_two_acceptable_frames_is_taken_as_on_arrival(ticks, seed):
    rng = random.Random(seed)
    held, arrival = _assembler(), _assembler()
    counter = 0
    for k, kinds in enumerate(ticks):
        counter += 1
        good = _dyn(rng.uniform(0, 150), counter)
        frames = []
        for kind in kinds:
            if kind in ("genuine", "copy"):
                frames.append(good)
            elif kind == "badcrc":
                frames.append(bytes([good[0] ^ 0x5A]) + good[1:])
            elif kind == "short":
                frames.append(good[:3])
            elif kind == "repeat":
                frames.append(_dyn(rng.uniform(0, 150), counter - 1))
            else:
                frames.append(_dyn(rng.uniform(0, 150), counter + 8))
        if len({d for d in frames if DYN.check(d) is None}) > 1:
            continue      # two different frames that pass the CRC: the conflict case, tested above
        for d in frames:
            held.hold(DYN.frame_id, d)
            arrival.update(DYN.frame_id, d, k * TICK_S)
        held.take_tick(k, k * TICK_S)
        assert held.values == arrival.values
        assert _rejected(held, DYN) == _rejected(arrival, DYN)
        assert held.received == arrival.received
        assert held.inputs(k * TICK_S) == arrival.inputs(k * TICK_S)


def test_the_runtime_holds_in_lockstep_and_takes_on_arrival_in_real_time():
    """Through EcuRuntime._receive: in lock-step a forged frame beside the genuine one is taken
    for nothing at the tick's step; the same two frames in real time are both taken on arrival."""
    from dbc.bus.opening import open_bus
    from firmware_py.runtime import EcuRuntime

    bus = open_bus({"interface": "virtual", "channel": f"arb-{random.random()}"})
    try:
        rt = EcuRuntime(EnergyManager(load_calibration(), "BM13"), CODEC, bus)

        def frame(data: bytes) -> can.Message:
            return can.Message(arbitration_id=DYN.frame_id, data=data, is_extended_id=False)

        rt._begin_lockstep()
        rt._receive(frame(_dyn(40.0, 1)), 0)
        rt._receive(frame(_dyn(200.0, 1)), 0)
        assert rt.assembler.values["vehicle_speed_kmh"] != pytest.approx(200.0)   # nothing taken yet
        assert not rt.assembler.take_tick(0, 0.0)
        assert rt.assembler.values["vehicle_speed_kmh"] != pytest.approx(200.0)
        rt._lockstep_inputs = False          # what run_realtime sets
        rt._receive(frame(_dyn(40.0, 2)), 1)
        rt._receive(frame(_dyn(200.0, 3)), 1)
        assert rt.assembler.values["vehicle_speed_kmh"] == pytest.approx(200.0)   # taken on arrival, as E2E allows
    finally:
        bus.shutdown()
