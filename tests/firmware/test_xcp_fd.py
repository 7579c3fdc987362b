"""XCP on a CAN FD bus (MAX_DTO 64: several signals a DTO, FD frames of the least valid length) and DAQ
time stamps (the ECU's tick clock in the first ODT of each list, read by pyxcp's own DAQ processor)."""

from __future__ import annotations

import struct
import threading
import time

import can
import pytest

from dbc.codec import default_codec
from firmware_py.core.calibration import load_calibration
from firmware_py.core.energy_manager import EnergyManager
from firmware_py.core.signals import Inputs, Outputs
from firmware_py.runtime import EcuRuntime
from firmware_py.xcp.protocol import ERR_DAQ_CONFIG, ERR_MEMORY_OVERFLOW, ERR_OUT_OF_RANGE, dto_frame_length, fd_frame_bits
from firmware_py.xcp.slave import XcpSlave, ecu_slave
from tests.firmware.test_xcp_attacks import Clock, unlock_frames

CAL = load_calibration()
TEN = ("tick", "u_f", "torque_cmd_front_nm", "torque_cmd_rear_nm", "torque_demand_nm", "t_stat_front_est_c",
       "t_stat_rear_est_c", "switch_count", "rear_speed_rpm", "battery_voltage_v")


def cmd(x: XcpSlave, *b: int) -> bytes:
    (r,) = x.command(bytes(b))
    return r


def unlocked(fd: bool) -> XcpSlave:
    x = ecu_slave(EnergyManager(CAL, "BM13"), clock=Clock(), fd=fd)
    assert cmd(x, 0xFF, 0)[0] == 0xFF
    for res in (0x01, 0x04):
        for f in unlock_frames(x, res):
            assert cmd(x, *f)[0] == 0xFF
    return x


def one_odt_list(x: XcpSlave, names: tuple[str, ...], mode: int, prescaler: int) -> list[bytes]:
    """ALLOC and WRITE a list of ``names`` in one ODT, set its mode; the answers of each command."""
    out = [cmd(x, 0xD6), cmd(x, 0xD5, 0, 1, 0), cmd(x, 0xD4, 0, 0, 0, 1), cmd(x, 0xD3, 0, 0, 0, 0, len(names)),
           cmd(x, 0xE2, 0, 0, 0, 0, 0)]
    out += [cmd(x, 0xE1, 0xFF, x.layout.by_name[n].size, 0, *struct.pack("<I", x.layout.by_name[n].address))
            for n in names]
    out.append(cmd(x, 0xE0, mode, 0, 0, 0, 0, prescaler, 0))
    return out


def test_fd_frame_lengths_and_bits():
    assert [dto_frame_length(n, True) for n in (1, 8, 9, 12, 13, 45, 48, 49, 64)] == [8, 8, 12, 12, 16, 48, 48, 64, 64]
    assert all(dto_frame_length(n, False) == 8 for n in (1, 8))
    # at one bit rate throughout an FD frame of 8 bytes is longer than a classical one (135 bits): its CRC
    assert 135 < fd_frame_bits(8, 500_000, 500_000) < 160
    # 48 bytes with a 2 Mbit/s data phase: 163 nominal bit times, 3.3 % of 500 kbit/s every 10 ms
    assert 160 < fd_frame_bits(48, 500_000, 2_000_000) < 166


def test_connect_reports_max_dto_64_on_fd_and_8_on_classical_can():
    for fd, dto in ((False, 8), (True, 64)):
        r = cmd(ecu_slave(EnergyManager(CAL, "BM13"), clock=Clock(), fd=fd), 0xFF, 0)
        assert r[3] == 8 and struct.unpack_from("<H", r, 4)[0] == dto   # MAX_CTO 8 both: commands stay classic


def test_ten_signals_share_one_fd_dto_with_the_tick_as_time_stamp_within_the_fd_budget():
    x = unlocked(fd=True)
    assert cmd(x, 0xDA)[1] & 0x10                                          # TIMESTAMP_SUPPORTED
    r = cmd(x, 0xD9)
    assert r[2] == 63 and r[5] == 0x64 and struct.unpack_from("<H", r, 6)[0] == 10   # 4 bytes, 1 ms x 10
    assert all(a == b"\xff" for a in one_odt_list(x, TEN, 0x10, 1))
    assert cmd(x, 0xDE, 1, 0, 0) == bytes((0xFE, ERR_OUT_OF_RANGE))        # every step: 3.3 % > the FD budget 0.9 %
    assert cmd(x, 0xE0, 0x10, 0, 0, 0, 0, 4, 0) == b"\xff"
    assert cmd(x, 0xDE, 1, 0, 0)[0] == 0xFF                                # every 4th step: 0.8 %
    frames, share = x.daq_load(x.daq)
    assert frames == 0.25 and 0.0080 < share < 0.0085
    out = Outputs(u_f=0.5, torque_cmd_front_nm=12.0, torque_cmd_rear_nm=-3.0, switch_count=7, ecu_mode=1)
    (dto,) = x.sample(70_001, Inputs(rear_speed_rpm=1000.0, battery_voltage_v=355.5), out)
    assert len(dto) == 1 + 4 + 40 and x.dto_frame(dto) == dto.ljust(48, b"\0")
    assert dto[0] == 0 and struct.unpack_from("<I", dto, 1)[0] == 70_001    # PID, then the tick
    vals = struct.unpack_from("<Iffffff", dto, 5)
    assert vals[:4] == (70_001, 0.5, 12.0, -3.0)
    assert x.sample(70_002, Inputs(), out) == []                           # prescaler 4


def test_classical_can_keeps_7_entries_an_odt_and_a_2_byte_time_stamp():
    x = unlocked(fd=False)
    got = one_odt_list(x, TEN[:1], 0x10, 3)
    assert all(a == b"\xff" for a in got)
    assert cmd(x, 0xD9)[5] == 0x62                                         # 2 bytes, 1 ms x 10
    assert cmd(x, 0xDE, 1, 0, 0)[0] == 0xFF
    (dto,) = x.sample(65_536 + 5, Inputs(), Outputs())
    assert dto == bytes((0,)) + struct.pack("<HI", 5, 65_541)             # the stamp wraps at 16 bits: 655 s
    assert cmd(x, 0xDE, 0, 0, 0)[0] == 0xFF
    assert cmd(x, 0xD6) == b"\xff" and cmd(x, 0xD5, 0, 1, 0) == b"\xff" and cmd(x, 0xD4, 0, 0, 0, 1) == b"\xff"
    assert cmd(x, 0xD3, 0, 0, 0, 0, 8) == bytes((0xFE, ERR_MEMORY_OVERFLOW))   # 8 entries: not on classical CAN
    # a first ODT of 7 bytes leaves no room for the stamp: refused at START, not sent cut short
    got = one_odt_list(x, ("tick", "ecu_mode", "split_mode", "limit_flags"), 0x10, 6)
    assert all(a == b"\xff" for a in got)
    assert cmd(x, 0xDE, 1, 0, 0) == bytes((0xFE, ERR_DAQ_CONFIG))
    assert cmd(x, 0xE0, 0x00, 0, 0, 0, 0, 6, 0) == b"\xff" and cmd(x, 0xDE, 1, 0, 0)[0] == 0xFF


def test_the_runtime_sends_fd_dtos_as_fd_frames_of_the_least_length_and_answers_as_classic_frames():
    codec = default_codec()
    ch = f"xcp-fd-{time.monotonic_ns()}"
    ecu_bus = can.Bus(interface="virtual", channel=ch, protocol=can.CanProtocol.CAN_FD)
    tap = can.Bus(interface="virtual", channel=ch, protocol=can.CanProtocol.CAN_FD)
    try:
        em = EnergyManager(CAL, "BM13")
        x = unlocked(fd=True)
        x.binding.em = em
        rt = EcuRuntime(em, codec, ecu_bus, xcp=x)
        assert all(a == b"\xff" for a in one_odt_list(x, TEN, 0x10, 4))
        assert cmd(x, 0xDE, 1, 0, 0)[0] == 0xFF
        rt._last_inp = Inputs()
        rt._xcp_daq(8, Outputs(u_f=0.25))
        rt._xcp_command(can.Message(arbitration_id=0x7F0, data=bytes((0xFD,)).ljust(8, b"\0"), is_extended_id=False))
        m1, m2 = tap.recv(1.0), tap.recv(1.0)
        assert m1.arbitration_id == 0x7F1 and m1.is_fd and m1.bitrate_switch and m1.dlc == 48
        assert struct.unpack_from("<IIf", m1.data, 1) == (8, 8, 0.25)
        assert m2.arbitration_id == 0x7F1 and not m2.is_fd and m2.dlc == 8 and m2.data[0] == 0xFF
        assert rt.encoder.sent[0x7F1] == 2
    finally:
        ecu_bus.shutdown()
        tap.shutdown()


def test_pyxcp_reads_the_ecus_tick_clock_as_each_samples_time_stamp():
    """pyxcp's DAQ processor with enable_timestamps: each sample's ts1 is the ECU's time of its step (tick x
    10 ms, in ns), counted from the list's first sample (pyxcp starts ts1 at 0)."""
    pytest.importorskip("pyxcp")
    from pyxcp.daq_stim import DaqList, DaqOnlinePolicy
    from pyxcp.master import Master

    from tests.firmware.test_xcp import DEV_XCP_KEY, _pyxcp_app, _serve, _session_module

    em = EnergyManager(CAL, "BM13")
    x = ecu_slave(em, clock=Clock())
    lay = x.layout
    ch = f"xcp-ts-{time.monotonic_ns()}"
    stop = threading.Event()
    th = threading.Thread(target=_serve, args=(ch, stop, x), daemon=True)
    th.start()
    samples: list = []

    class Collect(DaqOnlinePolicy):
        def on_daq_list(self, n, ts0, ts1, payload):
            samples.append((ts1, payload))

    app = _pyxcp_app(DEV_XCP_KEY)   # before the DaqList: pyxcp's global (else it parses sys.argv)
    names = ("tick", "u_f", "torque_cmd_front_nm")
    policy = Collect([DaqList(name="em", event_num=0, stim=False, enable_timestamps=True, priority=0, prescaler=3,
                              measurements=[(n, lay.by_name[n].address, 0, "U32" if n == "tick" else "F32")
                                            for n in names])])
    bus = can.Bus(interface="virtual", channel=ch)
    try:
        with Master("can", config=app, policy=policy, transport_layer_interface=bus) as m:
            m.connect()
            _session_module().unlock(m)
            policy.setup()
            policy.start()
            t_end = time.monotonic() + 30   # the samples, not a fixed sleep: beside a second job the serving thread runs late
            while len(samples) <= 20 and time.monotonic() < t_end:
                time.sleep(0.05)
            policy.stop()
            m.disconnect()
    finally:
        stop.set()
        th.join(timeout=5)
        bus.shutdown()
    assert len(samples) > 20
    tick0 = samples[0][1][0]
    for ts1, (tick, _u_f, _front) in samples:
        assert ts1 == (tick - tick0) * 10_000_000, (ts1, tick)   # the ECU's time of the step, not the master's
