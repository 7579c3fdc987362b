"""Input supervision of the ECU: E2E checks per frame, timeouts per message, substitutes, safe stop."""

import itertools
import math

import pytest

from dbc.bus.keys import session_pair
from dbc.codec import default_codec
from dbc.e2e import MAX_DELTA_COUNTER, E2EReceiver
from firmware_py.can_io import InputAssembler, input_messages
from firmware_py.core.calibration import load_calibration
from firmware_py.core.energy_manager import EnergyManager
from firmware_py.core.signals import EcuMode

CODEC = default_codec()
CAL = load_calibration()
SUP = CAL.ecu.supervision

# A plausible value for every input signal, so each message can be encoded.
VALUES = {"accel_pedal_pct": 20.0, "brake_pedal_pct": 0.0, "vehicle_speed_kmh": 50.0, "road_grade_pct": 0.0,
          "ambient_c": 25.0, "front_speed_rpm": 3000.0, "rear_speed_rpm": 3000.0, "front_torque_nm": 40.0,
          "rear_torque_nm": 40.0, "front_dc_current_a": 10.0, "rear_dc_current_a": 10.0, "front_motor_state": 1,
          "rear_motor_state": 1, "front_stator_c": 60.0, "rear_stator_c": 60.0, "front_rotor_c": 55.0,
          "rear_rotor_c": 55.0, "battery_voltage_v": 300.0, "battery_current_a": 20.0, "battery_soc_pct": 80.0,
          "discharge_limit_kw": 120.0, "charge_limit_kw": 60.0, "clutch_state": 3, "rear_clutch_closed": 1,
          "brake_decel_request_ms2": 0.0, "regen_request_nm": -200.0, "friction_brake_active": 0,
          "friction_brake_force_n": 0.0}


class Sender:
    """The vehicle's side: every input message at its DBC period, with its own alive counter, or
    signed by the plant's SecOC (a session set up with ``self.ecu``, the ECU's side)."""

    def __init__(self):
        self.msgs = input_messages(CODEC)
        self.counter = {m.frame_id: 0 for m in self.msgs}
        self.plant, self.ecu = session_pair(CODEC)

    def frames(self, tick, values=VALUES, skip=()):
        out = []
        for m in self.msgs:
            if tick % max(1, m.cycle_time_ms // 10) or m.name in skip:
                continue
            c = self.counter[m.frame_id]
            self.counter[m.frame_id] = (c + 1) % 16
            data = m.encode(values, c)
            out.append((m.frame_id, self.plant.sign(m, data) if m.secured else data))
        return out


def drive(asm, sender, ticks, start=0, skip=(), values=VALUES):
    """Feed ``ticks`` ticks of frames; returns the supervision mode after each tick."""
    modes = []
    for k in range(start, start + ticks):
        for fid, data in sender.frames(k, values, skip):
            asm.update(fid, data, k * 0.01)
        modes.append(asm.inputs(k * 0.01).supervision_mode)
    return modes


# -- E2E ----------------------------------------------------------------------------------
def _frames(name, n, start=0):
    m = CODEC[name]
    return m, [m.encode(VALUES, (start + i) % 16) for i in range(n)]


def test_a_counter_sequence_is_accepted_across_its_wrap():
    m, frames = _frames("BMS_Status", 40)
    rx = E2EReceiver(m)
    assert all(rx.check(f) is None for f in frames) and rx.rejected == {}


@pytest.mark.parametrize("lost", range(0, 6))
def test_lost_frames_up_to_max_delta_are_accepted_more_is_a_jump(lost):
    m, frames = _frames("BMS_Status", 10)
    rx = E2EReceiver(m)
    assert rx.check(frames[0]) is None
    why = rx.check(frames[1 + lost])
    assert why == (None if lost + 1 <= MAX_DELTA_COUNTER else "counter_jump")
    assert rx.check(frames[2 + lost]) is None  # re-synchronised either way


def test_repeated_counter_wrong_crc_and_wrong_length_are_rejected_and_counted():
    m, frames = _frames("BMS_Status", 3)
    rx = E2EReceiver(m)
    assert rx.check(frames[0]) is None
    assert rx.check(frames[0]) == "counter_repeat"
    bad = bytearray(frames[1])
    bad[3] ^= 0x10
    assert rx.check(bytes(bad)) == "crc"
    assert rx.check(frames[1][:-1]) == "length"
    assert rx.check(frames[1] + b"\0") == "length"
    assert rx.check(frames[1]) is None
    assert rx.rejected == {"counter_repeat": 1, "crc": 1, "length": 2}


def test_a_frame_on_the_wrong_id_fails_its_crc():
    """The data id is in the CRC: a frame that lands on another id of the same length does not check."""
    a, b = CODEC["INV_F_Status"], CODEC["INV_R_Status"]
    assert a.length == b.length
    assert b.check(a.encode(VALUES, 1)) == "crc"


# -- whole frames only --------------------------------------------------------------------
def test_a_rejected_frame_changes_no_signal():
    asm = InputAssembler(CODEC, SUP)
    m = CODEC["BMS_Status"]
    assert asm.update(m.frame_id, m.encode(VALUES, 0), 0.0)
    other = dict(VALUES, battery_voltage_v=250.0, battery_soc_pct=10.0)
    bad = bytearray(m.encode(other, 1))
    bad[0] ^= 1
    assert not asm.update(m.frame_id, bytes(bad), 0.01)
    inp = asm.inputs(0.01)
    assert (inp.battery_voltage_v, inp.battery_soc_pct) == pytest.approx((300.0, 80.0))


def test_an_implausible_signal_holds_the_whole_message():
    asm = InputAssembler(CODEC, SUP)
    m = CODEC["BMS_Status"]
    asm.update(m.frame_id, m.encode(VALUES, 0), 0.0)
    nan_v = dict(VALUES, battery_voltage_v=math.nan, battery_soc_pct=10.0)  # V_DC 'not available', SOC valid
    assert not asm.update(m.frame_id, m.encode(nan_v, 1), 0.01)
    inp = asm.inputs(0.01)
    assert inp.battery_voltage_v == pytest.approx(300.0) and inp.battery_soc_pct == pytest.approx(80.0)
    assert asm.supervisor.counts()["BMS_Status"] == {"implausible": 1}


# -- timeouts -----------------------------------------------------------------------------
def _after_loss(name, lost_ticks):
    tx = Sender()
    asm = InputAssembler(CODEC, SUP, tx.ecu)
    assert drive(asm, tx, 100)[-1] == EcuMode.NORMAL
    return asm, tx, drive(asm, tx, lost_ticks, start=100, skip=(name,))


def test_three_missed_periods_degrade_ten_fail_into_safe_stop():
    _, _, modes = _after_loss("VEH_Pedals", 30)
    # The last frame came at tick 99: missing once more than 3 periods (30 ms) have passed ...
    first_degraded = modes.index(EcuMode.DEGRADED)
    first_safe = modes.index(EcuMode.SAFE_STOP)
    assert first_degraded == SUP.miss_periods and first_safe == SUP.fail_periods
    assert set(modes[:first_degraded]) == {EcuMode.NORMAL}


def test_recovery_only_after_the_debounce_of_valid_frames():
    asm, tx, _ = _after_loss("VEH_Pedals", 30)
    modes = drive(asm, tx, 40, start=130)
    back = modes.index(EcuMode.NORMAL)
    assert back == SUP.recover_periods
    assert set(modes[:back]) == {EcuMode.SAFE_STOP}  # a failed input stays failed until the debounce


def test_a_substitute_message_only_degrades_and_is_replaced_by_its_conservative_value():
    asm, _, modes = _after_loss("ESP_Brake", 20)
    assert EcuMode.SAFE_STOP not in modes and modes[-1] == EcuMode.DEGRADED
    inp = asm.inputs(1.2)
    assert inp.regen_request_nm == SUP.substitutes["regen_request_nm"] == 0.0  # no recuperation
    assert asm.supervisor.counts()["ESP_Brake"] == {"timeout": 1}


def test_a_100_ms_message_has_its_own_period():
    _, _, modes = _after_loss("INV_F_Temps", 35)
    # Its last frame came at tick 90: missing once more than 3 x 100 ms have passed, at tick 121.
    assert modes[:21] == [EcuMode.NORMAL] * 21 and modes[21] == EcuMode.DEGRADED


def test_validity_bits_follow_the_messages():
    asm, _, _ = _after_loss("VEH_Pedals", 20)
    order = [m.codec.name for m in asm.supervisor.order]
    bits = asm.validity()
    assert not bits & (1 << order.index("VEH_Pedals"))
    assert bits | (1 << order.index("VEH_Pedals")) == (1 << len(order)) - 1


def test_nothing_received_yet_is_init_and_the_timeouts_start_at_the_first_frame():
    tx = Sender()
    asm = InputAssembler(CODEC, SUP, tx.ecu)
    assert asm.inputs(0.0).supervision_mode == EcuMode.INIT
    assert asm.inputs(5.0).supervision_mode == EcuMode.INIT  # a node booting late is not a fault
    modes = drive(asm, tx, 10, start=500)
    assert modes == [EcuMode.NORMAL] * 10
    assert asm.supervisor.totals().get("timeout", 0) == 0


def test_init_holds_zero_torque_and_ramps_in_once_the_inputs_have_come():
    em = EnergyManager(CAL, "BM13")
    tx = Sender()
    asm = InputAssembler(CODEC, SUP, tx.ecu)
    pedal = dict(VALUES, accel_pedal_pct=40.0)
    first = em.step(asm.inputs(0.0), 0.0)
    assert first.ecu_mode == EcuMode.INIT and first.torque_cmd_front_nm == first.torque_cmd_rear_nm == 0.0
    torque = []
    for k in range(1, 100):
        for fid, data in tx.frames(k, pedal):
            asm.update(fid, data, k * 0.01)
        out = em.step(asm.inputs(k * 0.01), k * 0.01)
        torque.append(out.torque_cmd_front_nm + out.torque_cmd_rear_nm)
    assert torque[0] < 0.05 * torque[-1]  # no step: ramps in over recover_ramp_s
    assert torque[round(SUP.recover_ramp_s / 0.01) + 2] == pytest.approx(torque[-1], rel=0.05)


# -- the safe stop in the energy manager ---------------------------------------------------
def test_safe_stop_ramps_torque_to_zero_within_100_ms_and_back_in_after_recovery():
    em = EnergyManager(CAL, "BM13")
    tx = Sender()
    asm = InputAssembler(CODEC, SUP, tx.ecu)
    pedal = dict(VALUES, accel_pedal_pct=40.0)
    torque = []
    for k in range(300):
        skip = ("VEH_Pedals",) if 150 <= k < 200 else ()
        for fid, data in tx.frames(k, pedal, skip):
            asm.update(fid, data, k * 0.01)
        out = em.step(asm.inputs(k * 0.01), k * 0.01)
        torque.append((out.ecu_mode, out.torque_cmd_front_nm + out.torque_cmd_rear_nm))
    t_normal = torque[140][1]
    assert t_normal > 20.0
    safe = next(k for k in range(150, 300) if torque[k][0] == EcuMode.SAFE_STOP)
    zero = next(k for k in range(safe, 300) if torque[k][1] == 0.0)
    assert zero - safe <= round(SUP.safe_stop_ramp_s / 0.01)
    # monotone ramp down, never a step up while stopping
    ramp = [t for _, t in torque[safe:zero + 1]]
    assert all(b <= a + 1e-9 for a, b in itertools.pairwise(ramp))
    back = next(k for k in range(200, 300) if torque[k][0] == EcuMode.NORMAL)
    # ramps in over recover_ramp_s: no jump of the car when the pedal comes back
    assert torque[back][1] < 0.1 * t_normal
    assert torque[back + round(SUP.recover_ramp_s / 0.01) + 5][1] == pytest.approx(t_normal, rel=0.05)


def test_the_dbc_documents_the_validity_bit_order_the_ecu_uses():
    import re

    from dbc import load_database

    comment = load_database().get_message_by_name("EM_Status2").get_signal_by_name("input_validity").comment
    documented = {int(i): n for i, n in re.findall(r"(\d+) ([A-Z]+_\w+)", comment)}
    assert documented == dict(enumerate(m.name for m in input_messages(CODEC)))
