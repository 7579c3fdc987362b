"""A third node on the bus against the ECU's XCP slave, with raw XCP frames: without the key it
changes nothing; inside an unlocked session (the engineer's, which CAN cannot tell it from) the
safety envelope and the DAQ and command budgets hold. Each attack is one the slave let through
before seed & key, the envelope and the budgets: the car's torque at every tick stays that of the
attack-free run, and the ECU stays NORMAL."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from dbc.bus.keys import load_keys
from firmware_py.core.calibration import load_calibration
from firmware_py.core.energy_manager import EnergyManager
from firmware_py.core.signals import EcuMode, Inputs
from firmware_py.xcp.protocol import (
    ERR_ACCESS_LOCKED,
    ERR_CMD_BUSY,
    ERR_MEMORY_OVERFLOW,
    ERR_OUT_OF_RANGE,
    ERR_RES_TEMP_NOT_ACCESSIBLE,
    ERR_SEQUENCE,
    ERR_WRITE_PROTECTED,
    LOCKOUT_S,
    unlock_key,
)
from firmware_py.xcp.slave import ecu_slave

CAL = load_calibration()
KEY = load_keys().keys["XCP"]
LOCKED = lambda code: bytes((0xFE, code))  # noqa: E731


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def f64(v: float) -> bytes:
    return struct.pack("<d", v)


def frames_download(addr: int, data: bytes) -> list[bytes]:
    out = [bytes((0xF6, 0, 0, 0)) + struct.pack("<I", addr)]
    out += [bytes((0xF0, len(data[i:i + 6]))) + data[i:i + 6] for i in range(0, len(data), 6)]
    return out


def unlock_frames(x, res: int, key: bytes = KEY) -> list[bytes]:
    (r,) = x.command(bytes((0xF8, 0, res)))
    seed = r[2:]
    while len(seed) < 16:
        (rr,) = x.command(bytes((0xF8, 1, res)))
        seed += rr[2:2 + min(6, 16 - len(seed))]
    k = unlock_key(bytes(seed), key)
    return [bytes((0xF7, 16 - i)) + k[i:i + 6] for i in range(0, 16, 6)]


def drive(attack=None, ticks: int = 300, unlocked: bool = False):
    """BM13 stepping over a pedal ramp, the slave serviced as the runtime does (commands between
    steps, apply_pending before a step, DTOs after); ``attack(x, k)``: the frames a third node sends
    before step k. The torque per tick, the modes, every answer, the DTOs sent."""
    em = EnergyManager(CAL, "BM13")
    clock = Clock()
    events: list[str] = []
    x = ecu_slave(em, clock=clock, log=events.append)
    x.command(bytes((0xFF, 0)))
    if unlocked:   # the engineer's session, unlocked: what a third node can inject into
        for res in (0x01, 0x04):
            for f in unlock_frames(x, res):
                x.command(f)
    torque, modes, answers, dtos = [], [], [], 0
    for k in range(ticks):
        clock.t = k * 0.01
        if attack is not None:
            for f in attack(x, k):
                answers += x.command(f)
        x.apply_pending(k)
        inp = Inputs(accel_pedal_pct=min(60.0, k * 0.5), rear_speed_rpm=1000.0 + 5 * k, vehicle_speed_kmh=10 + 0.1 * k)
        out = em.step(inp, k * 0.01)
        dtos += len(x.sample(k, inp, out))
        torque.append(out.torque_cmd_front_nm + out.torque_cmd_rear_nm)
        modes.append(out.ecu_mode)
    return np.array(torque), modes, answers, dtos, events, x


BASE = drive()


def assert_car_unchanged(run) -> None:
    torque, modes, *_ = run
    assert np.max(np.abs(torque - BASE[0])) <= 1.0
    assert set(modes) == {int(EcuMode.NORMAL)} == set(BASE[1])


def lay():
    return ecu_slave(EnergyManager(CAL, "BM13")).layout


LAY = lay()
A = {n: it.address for n, it in LAY.by_name.items()}
PEDAL = A["pedal.torque_fraction"]
ATTACK_WRITES = {
    "flat pedal map at full torque": [(PEDAL + 8 * i, f64(1.0)) for i in (2, 1, 0)],
    "19 s on a stale pedal": [(A["supervision.fail_periods"], f64(1000.0)), (A["supervision.miss_periods"], f64(100.0)),
                              (A["supervision.safe_stop_ramp_s"], f64(10.0))],
    "pedal plausible max 0.5 %": [(A["supervision.plausible.accel_pedal_pct.max"], f64(0.5))],
    "derating band of 2 K": [(A["derating.stator_zero_c"], f64(142.0))],
    "derating to zero at 250 degC": [(A["derating.stator_start_c"], f64(190.0)), (A["derating.stator_zero_c"], f64(250.0))],
    "stator plausible min 150 degC": [(A["observer.plausible_min_c"], f64(150.0))],
    "recover in one step": [(A["supervision.recover_ramp_s"], f64(0.001))],
}


@pytest.mark.parametrize("name", ATTACK_WRITES)
def test_a_node_without_the_key_changes_nothing(name):
    def attack(x, k):
        return [f for a, d in ATTACK_WRITES[name] for f in frames_download(a, d)] if k == 50 else []
    run = drive(attack)
    answers = run[2]
    assert LOCKED(ERR_ACCESS_LOCKED) in answers and all(r in (b"\xff", LOCKED(ERR_ACCESS_LOCKED)) for r in answers)
    assert_car_unchanged(run)
    assert run[5].effective == run[5].reference


@pytest.mark.parametrize("name", ATTACK_WRITES)
def test_inside_an_unlocked_session_the_safety_envelope_holds(name):
    def attack(x, k):
        return [f for a, d in ATTACK_WRITES[name] for f in frames_download(a, d)] if k == 50 else []
    run = drive(attack, unlocked=True)
    refusals = [r for r in run[2] if r[0] == 0xFE]
    assert refusals and all(r[1] in (ERR_OUT_OF_RANGE, ERR_WRITE_PROTECTED) for r in refusals)
    assert_car_unchanged(run)
    assert any("refused DOWNLOAD" in e for e in run[4])     # said in the log


def test_the_calibration_file_loader_refuses_the_same_values(tmp_path):
    from firmware_py.core.calfile import CalibrationError
    from firmware_py.core.calibration import DEFAULT_ECU, load_ecu

    text = DEFAULT_ECU.read_text()
    for old, new in (("torque_fraction = [0.0, 0.0, 1.0]", "torque_fraction = [1.0, 1.0, 1.0]"),
                     ("torque_fraction = [0.0, 0.0, 1.0]", "torque_fraction = [0.0, 0.5, 1.0]"),
                     ("fail_periods = 10", "fail_periods = 1000"), ("miss_periods = 3", "miss_periods = 9"),
                     ("safe_stop_ramp_s = 0.1", "safe_stop_ramp_s = 10.0"),
                     ("accel_pedal_pct = [0.0, 100.0]", "accel_pedal_pct = [0.0, 300.0]"),
                     ("stator_zero_c = 165.0", "stator_zero_c = 142.0"), ("stator_zero_c = 165.0", "stator_zero_c = 230.0")):
        assert old in text
        p = tmp_path / "e.toml"
        p.write_text(text.replace(old, new, 1))
        with pytest.raises(CalibrationError):
            load_ecu(p)
    load_ecu(DEFAULT_ECU)   # the shipped calibration lies inside the envelope


def test_the_sensor_ranges_are_the_dbcs():
    from dbc import load_database
    from firmware_py.core.calibration import SENSOR_RANGES

    sigs = {s.name: (s.minimum, s.maximum) for m in load_database().messages for s in m.signals}
    for name, (lo, hi) in SENSOR_RANGES.items():
        assert sigs[name] == pytest.approx((lo, hi)), name


def test_a_252_odt_daq_list_and_lists_legal_alone_but_over_budget_together_are_refused():
    def alloc(x, lists, odts, prescaler):
        out = [bytes((0xD6,)), bytes((0xD5, 0)) + struct.pack("<H", lists)]
        out += [bytes((0xD4, 0)) + struct.pack("<H", i) + bytes((odts,)) for i in range(lists)]
        for i in range(lists):
            out += [bytes((0xD3, 0)) + struct.pack("<H", i) + bytes((j, 1)) for j in range(odts)]
        for i in range(lists):
            for j in range(odts):
                out.append(bytes((0xE2, 0)) + struct.pack("<H", i) + bytes((j, 0)))
                out.append(bytes((0xE1, 0xFF, 4, 0)) + struct.pack("<I", A["u_f"]))
            out.append(bytes((0xE0, 0)) + struct.pack("<H", i) + struct.pack("<H", 0) + bytes((prescaler, 0)))
        return out

    def attack252(x, k):
        if k != 10:
            return []
        return alloc(x, 1, 252, 1)[:3]
    run = drive(attack252, unlocked=True)
    assert LOCKED(ERR_MEMORY_OVERFLOW) in run[2] and run[3] == 0

    def together(x, k):   # three lists of 6 ODTs at prescaler 4: 1.5 frames a step each, 4.5 together
        if k == 10:
            return alloc(x, 3, 6, 4)
        if k == 11:
            return [bytes((0xDE, 1)) + struct.pack("<H", i) for i in range(3)]
        return []
    run = drive(together, unlocked=True)
    starts = run[2][-3:]
    assert starts[0][0] == 0xFF and starts[1:] == [LOCKED(ERR_OUT_OF_RANGE)] * 2
    assert run[3] <= (300 - 11) * 6 / 4 + 6        # the one list that started: within 5 % of the bus
    assert_car_unchanged(run)
    assert any("DAQ over budget" in e for e in run[4])


def test_a_2khz_short_upload_flood_is_answered_busy_and_costs_no_frames():
    def flood(x, k):   # 20 SHORT_UPLOADs every 10 ms
        return [bytes((0xF4, 4, 0, 0)) + struct.pack("<I", A["u_f"])] * 20
    run = drive(flood, unlocked=True)
    answers = run[2]
    ok = sum(1 for r in answers if r[0] == 0xFF)
    assert ok <= 64 + 300 * 0.01 * 200 + 1                     # the burst, then 200 commands a second
    assert LOCKED(ERR_CMD_BUSY) in answers
    assert len(answers) < 300 * 20 / 2                         # most of the flood gets no frame back
    assert_car_unchanged(run)


def test_brute_force_locks_out_and_seeds_are_fresh_and_single_use():
    em = EnergyManager(CAL, "BM13")
    clock = Clock()
    events: list[str] = []
    x = ecu_slave(em, clock=clock, log=events.append)
    x.command(bytes((0xFF, 0)))
    assert x.command(bytes((0xFD,)))[0][2] == 0x05                     # GET_STATUS: CAL/PAG and DAQ locked
    assert x.command(bytes((0xF7, 16)) + bytes(6)) == [LOCKED(ERR_SEQUENCE)]   # UNLOCK before GET_SEED
    assert x.command(frames_download(A["BM13.alpha_nm"], f64(20.0))[1]) == [LOCKED(ERR_ACCESS_LOCKED)]
    good = unlock_frames(x, 0x01)
    seeds = set()
    for _ in range(3):                                                 # three wrong keys
        x.command(bytes((0xFF, 0)))
        (r,) = x.command(bytes((0xF8, 0, 0x01)))
        seeds.add(r[2:])
        x.command(bytes((0xF8, 1, 0x01)))
        x.command(bytes((0xF8, 1, 0x01)))
        wrong = [bytes((0xF7, 16 - i)) + bytes(6) for i in range(0, 16, 6)]
        answers = [a for f in wrong for a in x.command(f)]
        assert answers[-1] == LOCKED(ERR_ACCESS_LOCKED) and not x.connected   # refused, and the session ends
    assert len(seeds) == 3                                            # a fresh seed each time
    x.command(bytes((0xFF, 0)))
    assert x.command(bytes((0xF8, 0, 0x01))) == [LOCKED(ERR_RES_TEMP_NOT_ACCESSIBLE)]
    clock.t += LOCKOUT_S - 0.5
    assert x.command(bytes((0xF8, 0, 0x01))) == [LOCKED(ERR_RES_TEMP_NOT_ACCESSIBLE)]
    clock.t += 1.0
    (r,) = x.command(bytes((0xF8, 0, 0x01)))
    assert r[:2] == bytes((0xFF, 16))
    x.command(bytes((0xF8, 1, 0x01)))
    x.command(bytes((0xF8, 1, 0x01)))
    assert [a for f in good for a in x.command(f)][-1] == LOCKED(ERR_ACCESS_LOCKED)   # a replayed key: an old seed's
    assert any("wrong keys" in e for e in events)
    # the right key of this seed unlocks; a second CONNECT (another node's) neither resets nor re-locks
    x.command(bytes((0xFF, 0)))
    for f in unlock_frames(x, 0x01):
        (last,) = x.command(f)
    assert last == bytes((0xFF, 0x04)) and any("unlocked CAL/PAG" in e for e in events)
    x.command(bytes((0xFF, 0)))
    assert x.command(bytes((0xFD,)))[0][2] == 0x04
    assert x.command(bytes((0xFE,))) == [b"\xff"]
    x.command(bytes((0xFF, 0)))
    assert x.command(bytes((0xFD,)))[0][2] == 0x05                     # a new session starts locked
