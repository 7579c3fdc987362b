"""The communication matrix: strict DBC, fast codec = cantools, E2E, bus load, bad files."""

import math
import subprocess
import sys

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dbc import DBC_PATH, DbcError, load_database
from dbc.codec import Codec
from dbc.e2e import crc8_sae_j1850, frame_crc

DB = load_database()
CODEC = Codec(DB)


def test_strict_load_and_every_frame_has_a_cycle_time_and_sender():
    assert len(DB.messages) >= 14
    for m in DB.messages:
        event = m.dbc.attributes["GenMsgSendType"].value == "Event" if "GenMsgSendType" in m.dbc.attributes else False
        # Without a cycle: the freshness handshake and XCP (a master's commands and their answers, on demand)
        on_demand = CODEC[m.name].handshake or m.name in ("XCP_Cmd", "XCP_Res")
        assert (m.cycle_time or (event and on_demand)) and m.senders, m.name
        for s in m.signals:
            assert s.byte_order == "little_endian"


def test_cantools_dump_shows_it():
    p = subprocess.run([sys.executable, "-m", "cantools", "dump", "--with-comments", str(DBC_PATH)], capture_output=True,
                       text=True)
    assert p.returncode == 0 and "EM_TorqueCmd" in p.stdout and "Cycle time:     10 ms" in p.stdout
    # the signal comments (tests/dbc/test_dbc_docs.py: every signal has one), units and value tables
    assert "is HELLO" in p.stdout and "No unit: a flag set." in p.stdout and "[km/h]" in p.stdout
    assert "3 safe_stop" in p.stdout


def test_required_content():
    names = {m.name for m in DB.messages}
    assert {"VEH_Pedals", "VEH_Dynamics", "INV_F_Status", "INV_R_Status", "INV_F_Temps", "INV_R_Temps",
            "BMS_Status", "BMS_Limits", "CLU_Status", "ESP_Brake", "EM_TorqueCmd", "EM_Status", "EM_Status2",
            "SIM_Sync", "EM_Ack"} <= names
    for name in ("VEH_Pedals", "INV_F_Status", "BMS_Status", "ESP_Brake", "EM_TorqueCmd"):
        assert CODEC[name].protected or CODEC[name].secured, name  # safety-relevant: counter + CRC, or MAC + freshness


def test_crc8_sae_j1850_check_values():
    # the published check value of CRC-8/SAE-J1850 (poly 0x1D, init 0xFF, xorout 0xFF)
    assert crc8_sae_j1850(b"123456789") == 0x4B
    from crc import Calculator, Crc8  # the pure-Python library agrees on arbitrary data

    calc = Calculator(Crc8.SAEJ1850)
    for data in (b"", b"\x00", b"\xff" * 8, bytes(range(7)), b"opener"):
        assert crc8_sae_j1850(data) == calc.checksum(data)


def test_e2e_frames_check_and_detect_corruption():
    m = CODEC["INV_F_Status"]
    data = m.encode({"front_speed_rpm": 1234.5, "front_torque_nm": 45.6, "front_motor_state": 1}, counter=7)
    assert m.check(data) is None and m.counter(data) == 7
    assert data[0] == frame_crc(m.data_id, data[1:])
    bad = bytes([data[0]]) + bytes([data[1] ^ 0x10]) + data[2:]
    assert m.check(bad) == "crc"
    assert m.check(data[:-1]) == "length"


MSGS = list(DB.messages)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(MSGS), st.data())
def test_fast_codec_equals_cantools(msg, data):
    """Any raw payload decodes alike; any in-range value encodes alike."""
    codec = CODEC.by_id[msg.frame_id]
    payload = data.draw(st.binary(min_size=msg.length, max_size=msg.length))
    ours = codec.decode(payload)
    ref = msg.decode(payload, decode_choices=False, scaling=True)
    for s in msg.signals:
        if codec.signals[[x.name for x in codec.signals].index(s.name)].sna is not None and math.isnan(ours[s.name]):
            continue  # the 'not available' raw value: NaN by design
        assert ours[s.name] == pytest.approx(float(ref[s.name]), abs=1e-9), s.name
    values = {}
    for s in msg.signals:
        lo, hi = s.minimum, s.maximum
        # (a 64-bit raw signal's maximum, 2^64 - 1, is 2^64 as a float, one past what cantools encodes:
        # the value just below it in floats is the top of its range)
        top = math.nextafter(hi, lo) if s.length > 53 else hi
        values[s.name] = min(data.draw(st.integers(0, 1000)) / 1000 * (hi - lo) + lo, top)
    ref_bytes = msg.encode(dict(values.items()), scaling=True, strict=False)
    ours_bytes = codec.encode(values, counter=int(values.get("e2e_counter", 0)))
    if not codec.protected:
        dec_a, dec_b = codec.decode(ours_bytes), msg.decode(ref_bytes, decode_choices=False)
        for s in msg.signals:
            if not math.isnan(dec_a[s.name]):
                assert dec_a[s.name] == pytest.approx(float(dec_b[s.name]), abs=s.scale * 1.01), s.name


def test_not_available_round_trip():
    m = CODEC["INV_F_Temps"]
    d = m.decode(m.encode({"front_stator_c": math.nan, "front_rotor_c": 61.2}))
    assert math.isnan(d["front_stator_c"]) and d["front_rotor_c"] == pytest.approx(61.2)
    # a real value whose raw code would collide with 'not available' is moved off it
    top = 4095 * 0.1 - 50
    assert not math.isnan(m.decode(m.encode({"front_stator_c": top}))["front_stator_c"])


def test_saturation():
    m = CODEC["EM_TorqueCmd"]
    d = m.decode(m.encode({"torque_cmd_front_nm": 1e6, "torque_cmd_rear_nm": -1e6}))
    assert d["torque_cmd_front_nm"] == pytest.approx(409.55) and d["torque_cmd_rear_nm"] == pytest.approx(-409.6)


def test_bus_load_below_35_percent(root):
    p = subprocess.run([sys.executable, str(root / "scripts" / "bus_load.py")], capture_output=True, text=True)
    assert p.returncode == 0, p.stdout
    load = float(p.stdout.strip().splitlines()[-1].split(":")[1].split("%")[0])
    assert 10 < load <= 35


def test_malformed_dbc_is_one_line(tmp_path, one_line_error):
    bad = tmp_path / "bad.dbc"
    bad.write_text(DBC_PATH.read_text().replace("BO_ 512 EM_TorqueCmd: 8 EM", "BO_ 512 EM_TorqueCmd: six EM"))
    with pytest.raises(DbcError) as exc:
        load_database(bad)
    assert str(bad) in str(exc.value) and "\n" not in str(exc.value)
    overlap = tmp_path / "overlap.dbc"
    overlap.write_text(DBC_PATH.read_text().replace(" SG_ torque_cmd_rear_nm : 14|14@1-", " SG_ torque_cmd_rear_nm : 10|14@1-"))
    with pytest.raises(DbcError, match="malformed DBC"):
        load_database(overlap)
    with pytest.raises(DbcError, match="no such DBC file"):
        load_database(tmp_path / "none.dbc")
    p = subprocess.run([sys.executable, "-m", "firmware_py", "--dbc", str(bad), "-i", "virtual", "-c", "x"],
                       capture_output=True, text=True, timeout=60)
    one_line_error(p, "malformed DBC")


def test_state_enums_agree_with_the_dbc_value_tables():
    """The clutch and ECU-mode codes are defined once, in the DBC; both nodes' enums must match it."""
    from firmware_py.core.signals import ClutchState, EcuMode
    from vehicle_sim.plant.model import Clutch

    clutch = {int(k): str(v) for k, v in DB.get_message_by_name("CLU_Status").get_signal_by_name("clutch_state").choices.items()}
    assert clutch == {c.value: c.name.lower() for c in Clutch} == {c.value: c.name.lower() for c in ClutchState}
    modes = {int(k): str(v) for k, v in DB.get_message_by_name("EM_Status").get_signal_by_name("ecu_mode").choices.items()}
    assert modes == {m.value: m.name.lower() for m in EcuMode}
