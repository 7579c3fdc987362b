"""The ECU's XCP slave (firmware_py/xcp/slave.py) and its memory image (firmware_py/xcp/image.py).

Packet by packet, as the standard writes them, and then with pyxcp, a real XCP
master from PyPI, over a python-can bus against the ECU's own runtime."""

from __future__ import annotations

import importlib.util
import struct
import threading
import time
from dataclasses import replace
from pathlib import Path

import can
import numpy as np
import pytest

from dbc.bus.keys import load_keys
from dbc.codec import default_codec
from firmware_py.core.calibration import load_calibration
from firmware_py.core.energy_manager import EnergyManager
from firmware_py.core.signals import EcuMode, Inputs, Outputs
from firmware_py.core.split import lookup
from firmware_py.xcp.image import CAL_BASE, MEAS_BASE
from firmware_py.xcp.protocol import (
    ERR_ACCESS_DENIED,
    ERR_CMD_SYNTAX,
    ERR_CMD_UNKNOWN,
    ERR_DAQ_CONFIG,
    ERR_OUT_OF_RANGE,
    ERR_RES_TEMP_NOT_ACCESSIBLE,
    ERR_SEQUENCE,
    ERR_WRITE_PROTECTED,
    unlock_key,
)
from firmware_py.xcp.slave import ecu_slave

CAL = load_calibration()


DEV_XCP_KEY = load_keys().keys["XCP"]


def unlock(x, resource: int, key: bytes = DEV_XCP_KEY) -> bytes:
    """GET_SEED (first part, then the remaining ones), UNLOCK with AES-128-CMAC(key, seed) in 6-byte parts:
    the last answer."""
    r = cmd(x, 0xF8, 0, resource)
    assert r[0] == 0xFF, r.hex()
    total, seed = r[1], r[2:]
    while len(seed) < total:
        r = cmd(x, 0xF8, 1, resource)
        seed += r[2:2 + min(6, total - len(seed))]
    k = unlock_key(bytes(seed), key)
    for i in range(0, 16, 6):
        r = cmd(x, 0xF7, 16 - i, *k[i:i + 6])
    return r


class Clock:
    """A master that sends a command every 10 ms (one per real-time tick): within the command budget."""

    def __init__(self, dt: float = 0.01) -> None:
        self.t, self.dt = 0.0, dt

    def __call__(self) -> float:
        self.t += self.dt
        return self.t


@pytest.fixture
def ecu():
    em = EnergyManager(CAL, "BM13")
    x = ecu_slave(em, clock=Clock())
    assert x.command(bytes((0xFF, 0))) == [bytes((0xFF, 0x05, 0x80, 8, 8, 0, 1, 1))]
    assert unlock(x, 0x01) == bytes((0xFF, 0x04)) and unlock(x, 0x04) == bytes((0xFF, 0x00))
    return em, x


def cmd(x, *b) -> bytes:
    (res,) = x.command(bytes(b))
    return res


def set_mta(x, addr: int) -> bytes:
    return cmd(x, 0xF6, 0, 0, 0, *struct.pack("<I", addr))


def download(x, addr: int, data: bytes) -> list[bytes]:
    """SET_MTA, then DOWNLOADs of at most 6 bytes (classical CAN): the answers."""
    assert set_mta(x, addr) == b"\xff"
    return [cmd(x, 0xF0, len(data[i:i + 6]), *data[i:i + 6]) for i in range(0, len(data), 6)]


def upload(x, addr: int, n: int) -> bytes:
    set_mta(x, addr)
    out = b""
    while len(out) < n:
        k = min(7, n - len(out))
        r = cmd(x, 0xF5, k)
        assert r[0] == 0xFF, r.hex()
        out += r[1:1 + k]
    return out


def addr(x, name: str) -> int:
    return x.layout.by_name[name].address


def test_a_slave_answers_nothing_before_connect_and_the_standard_error_for_unknown_or_short_commands():
    x = ecu_slave(EnergyManager(CAL, "BM13"))
    assert x.command(bytes((0xFD,))) == []                      # GET_STATUS while disconnected: silence
    assert x.command(bytes((0xFF, 0)))[0][0] == 0xFF
    assert cmd(x, 0xC0) == bytes((0xFE, ERR_CMD_UNKNOWN))       # not a command of the slave
    assert cmd(x, 0xEF, 1, 0) == bytes((0xFE, ERR_CMD_UNKNOWN))  # DOWNLOAD_NEXT: no master block mode
    assert cmd(x, 0xF6, 0) == bytes((0xFE, ERR_CMD_SYNTAX))     # SET_MTA without its address
    assert cmd(x, 0xFC) == bytes((0xFE, 0x00))                  # SYNCH: ERR_CMD_SYNCH, as the standard says
    assert cmd(x, 0xFE) == b"\xff"
    assert x.command(bytes((0xFD,))) == []


def test_get_id_names_the_a2l_and_upload_reads_it_through_the_mta(ecu):
    _, x = ecu
    r = cmd(x, 0xFA, 1)
    n = struct.unpack_from("<I", r, 4)[0]
    assert r[:2] == b"\xff\x00" and n == len(x.layout.epk)
    got = b"".join(cmd(x, 0xF5, min(7, n - i))[1:] for i in range(0, n, 7))
    assert got.decode() == x.layout.epk == x.layout.a2l_name and got.startswith(b"opener_em_")


def test_alpha_and_beta_upload_as_the_float64_the_step_uses(ecu):
    em, x = ecu
    a, b = struct.unpack("<dd", upload(x, addr(x, "BM13.alpha_nm"), 16))
    assert (a, b) == (em.design.alpha_nm, em.design.beta_nm) == (40.0, 10.0)


def test_half_a_value_is_never_used_and_the_whole_one_is_used_from_the_next_step(ecu):
    em, x = ecu
    new = struct.pack("<d", 25.0)
    assert download(x, addr(x, "BM13.alpha_nm"), new[:6]) == [b"\xff"]
    assert x.apply_pending(7) == [] and em.design.alpha_nm == 40.0      # 6 of 8 bytes: nothing changed
    assert upload(x, addr(x, "BM13.alpha_nm"), 8) == struct.pack("<d", 40.0)   # reads the value in use
    assert download(x, addr(x, "BM13.alpha_nm") + 6, new[6:]) == [b"\xff"]
    assert em.design.alpha_nm == 40.0                                     # ... applied at the next step only
    (rec,) = x.apply_pending(8)
    assert em.design.alpha_nm == 25.0 and em.design.beta_nm == 10.0
    assert rec == {"address": addr(x, "BM13.alpha_nm"), "symbol": "BM13.alpha_nm", "old": 40.0, "new": 25.0,
                   "data": new.hex(), "tick": 8}
    assert x.apply_pending(9) == []


def test_a_half_written_value_is_dropped_at_disconnect(ecu):
    em, x = ecu
    download(x, addr(x, "BM13.alpha_nm"), struct.pack("<d", 25.0)[:6])
    assert cmd(x, 0xFE) == b"\xff" and cmd(x, 0xFF, 0)[0] == 0xFF
    download(x, addr(x, "BM13.alpha_nm") + 6, struct.pack("<d", 25.0)[6:])
    assert x.apply_pending(1) == [] and em.design.alpha_nm == 40.0


@pytest.mark.parametrize("value", [600.0, -1.0, float("nan"), float("inf")])
def test_a_value_outside_the_a2l_limits_is_refused_whole(ecu, value):
    em, x = ecu
    answers = download(x, addr(x, "BM13.alpha_nm"), struct.pack("<d", value))
    assert answers == [b"\xff", bytes((0xFE, ERR_OUT_OF_RANGE))]
    assert x.apply_pending(1) == [] and em.design.alpha_nm == 40.0
    assert upload(x, addr(x, "BM13.alpha_nm"), 8) == struct.pack("<d", 40.0)
    # the refused bytes are gone: completing the element later does not bring them back
    assert download(x, addr(x, "BM13.alpha_nm") + 6, struct.pack("<d", 40.0)[6:]) == [b"\xff"]
    assert x.apply_pending(2) == []


def test_a_write_that_breaks_a_constraint_between_values_is_refused(ecu):
    em, x = ecu
    start = em.derating.stator_start_c
    r = download(x, addr(x, "derating.stator_zero_c"), struct.pack("<d", start - 1.0))
    assert r[-1] == bytes((0xFE, ERR_OUT_OF_RANGE))
    r = download(x, addr(x, "supervision.fail_periods"), struct.pack("<d", 2.0))   # below miss_periods (3)
    assert r[-1] == bytes((0xFE, ERR_OUT_OF_RANGE)) and x.apply_pending(1) == []


def test_writes_outside_the_image_to_measurements_and_to_read_only_axes_are_refused(ecu):
    _, x = ecu
    assert download(x, 0x00000100, b"\x00") == [bytes((0xFE, ERR_ACCESS_DENIED))]
    assert download(x, CAL_BASE + len(x.working), b"\x00") == [bytes((0xFE, ERR_ACCESS_DENIED))]
    assert download(x, CAL_BASE + len(x.working) - 1, b"\x00\x00") == [bytes((0xFE, ERR_ACCESS_DENIED))]
    assert download(x, MEAS_BASE, b"\x00") == [bytes((0xFE, ERR_WRITE_PROTECTED))]
    assert set(download(x, addr(x, "split.traction.speed_rpm"), struct.pack("<d", 1.0))) == \
        {bytes((0xFE, ERR_WRITE_PROTECTED))}
    set_mta(x, 0x00000100)
    assert cmd(x, 0xF5, 4) == bytes((0xFE, ERR_ACCESS_DENIED))         # nor read
    assert cmd(x, 0xF4, 4, 0, 0, *struct.pack("<I", 0xFFFFFFF0)) == bytes((0xFE, ERR_ACCESS_DENIED))
    assert cmd(x, 0xF5, 8) == bytes((0xFE, ERR_OUT_OF_RANGE))          # more than a CTO holds


def test_no_calibration_change_while_the_ecu_is_in_safe_stop_but_the_reference_page_always(ecu):
    em, x = ecu
    download(x, addr(x, "BM13.alpha_nm"), struct.pack("<d", 25.0))
    x.apply_pending(9)
    x.sample(10, Inputs(), Outputs(ecu_mode=int(EcuMode.SAFE_STOP)))
    assert download(x, addr(x, "supervision.safe_stop_ramp_s"), struct.pack("<d", 0.15))[-1] == \
        bytes((0xFE, ERR_RES_TEMP_NOT_ACCESSIBLE))
    assert upload(x, addr(x, "BM13.alpha_nm"), 8) == struct.pack("<d", 25.0)          # reading is fine
    # the way back to the shipped calibration is always open: the copy, and the ECU onto the reference page
    assert cmd(x, 0xE4, 0, 1, 0, 0) == b"\xff"
    (rec,) = x.apply_pending(11)
    assert (rec["symbol"], rec["new"]) == ("BM13.alpha_nm", 40.0) and em.design.alpha_nm == 40.0
    assert cmd(x, 0xEB, 0x01, 0, 1) == b"\xff"
    assert cmd(x, 0xEB, 0x01, 0, 0) == bytes((0xFE, ERR_RES_TEMP_NOT_ACCESSIBLE))   # not back off it
    x.sample(11, Inputs(), Outputs(ecu_mode=int(EcuMode.NORMAL)))
    assert cmd(x, 0xEB, 0x01, 0, 0) == b"\xff"
    assert download(x, addr(x, "supervision.safe_stop_ramp_s"), struct.pack("<d", 0.15))[-1] == b"\xff"
    x.apply_pending(12)
    assert em.sup.safe_stop_ramp_s == 0.15


def test_the_reference_page_and_copying_it_back(ecu):
    em, x = ecu
    a = addr(x, "BM13.alpha_nm")
    download(x, a, struct.pack("<d", 25.0))
    x.apply_pending(1)
    assert cmd(x, 0xEB, 0x01, 0, 1) == b"\xff"                 # the ECU on the reference page
    (rec,) = x.apply_pending(2)
    assert em.design.alpha_nm == 40.0 and (rec["old"], rec["new"]) == (25.0, 40.0)
    assert cmd(x, 0xEA, 0x01, 0) == b"\xff\x00\x00\x01"
    assert upload(x, a, 8) == struct.pack("<d", 25.0)         # XCP still reads the working page
    assert cmd(x, 0xEB, 0x02, 0, 1) == b"\xff"
    assert upload(x, a, 8) == struct.pack("<d", 40.0)
    assert set(download(x, a, struct.pack("<d", 30.0))) == {bytes((0xFE, ERR_WRITE_PROTECTED))}
    assert cmd(x, 0xEB, 0x83, 0, 0) == b"\xff"                 # both back on the working page
    x.apply_pending(3)
    assert em.design.alpha_nm == 25.0
    assert cmd(x, 0xE4, 0, 0, 0, 1) == bytes((0xFE, ERR_WRITE_PROTECTED))   # the reference is read-only
    assert cmd(x, 0xE4, 0, 1, 0, 0) == b"\xff"                 # reference -> working: the files again
    x.apply_pending(4)
    assert em.design.alpha_nm == 40.0 and x.differences() == []


def test_the_active_design_and_a_split_table_cell_are_calibratable(ecu):
    em, x = ecu
    names = list(CAL.ecu.designs)
    assert download(x, addr(x, "strategy.active"), bytes((names.index("BM2"),))) == [b"\xff"]
    x.apply_pending(1)
    assert em.design.name == "BM2"
    assert download(x, addr(x, "strategy.active"), bytes((len(names),)))[-1] == bytes((0xFE, ERR_OUT_OF_RANGE))
    it = x.layout.by_name["split.traction.V305_Tf60_Tr60"]
    t = em.mm.traction
    i, j = t.axes_lists[0].index(100.0), t.axes_lists[1].index(2000.0)
    before = lookup(t, 100.0, 2000.0, 305.0, 60.0, 60.0)
    new = 0.35 if before != 0.35 else 0.15
    download(x, it.address + (i * it.shape[1] + j) * 8, struct.pack("<d", new))
    (rec,) = x.apply_pending(2)
    assert rec["symbol"] == f"split.traction.V305_Tf60_Tr60[{i},{j}]" and rec["old"] == before
    assert lookup(em.mm.traction, 100.0, 2000.0, 305.0, 60.0, 60.0) == new
    # the loaded calibration itself is untouched: another ECU of the same files reads the old value
    assert lookup(CAL.motor_map.traction, 100.0, 2000.0, 305.0, 60.0, 60.0) == before


def test_a_predictive_design_is_refused_by_an_ecu_without_the_predictor():
    em = EnergyManager(replace(CAL, predictors=None), "BM13")
    x = ecu_slave(em, clock=Clock())
    x.command(bytes((0xFF, 0)))
    unlock(x, 0x01)
    r = download(x, x.layout.by_name["strategy.active"].address, bytes((list(CAL.ecu.designs).index("PRED2"),)))
    assert r == [bytes((0xFE, ERR_OUT_OF_RANGE))] and em.design.name == "BM13"


def test_dynamic_daq_sequence_limits_and_the_dtos_of_the_10ms_event(ecu):
    _, x = ecu
    assert cmd(x, 0xD4, 0, 0, 0, 1) == bytes((0xFE, ERR_OUT_OF_RANGE))     # ALLOC_ODT: no DAQ list yet
    assert cmd(x, 0xD6) == b"\xff"
    assert cmd(x, 0xD3, 0, 0, 0, 0, 1) == bytes((0xFE, ERR_OUT_OF_RANGE))
    assert cmd(x, 0xD5, 0, 1, 0) == b"\xff"
    assert cmd(x, 0xD3, 0, 0, 0, 0, 1) == bytes((0xFE, ERR_SEQUENCE))     # entries before ALLOC_ODT
    assert cmd(x, 0xD5, 0, 1, 0) == bytes((0xFE, ERR_SEQUENCE))          # ALLOC_DAQ twice
    assert cmd(x, 0xD4, 0, 0, 0, 2) == b"\xff"
    assert cmd(x, 0xD3, 0, 0, 0, 0, 2) == b"\xff" and cmd(x, 0xD3, 0, 0, 0, 1, 1) == b"\xff"
    assert cmd(x, 0xD4, 0, 0, 0, 1) == bytes((0xFE, ERR_SEQUENCE))       # no ODT after entries
    assert cmd(x, 0xE2, 0, 0, 0, 0, 0) == b"\xff"
    w = lambda name, n: cmd(x, 0xE1, 0xFF, n, 0, *struct.pack("<I", addr(x, name)))  # noqa: E731
    assert w("tick", 4) == b"\xff" and w("ecu_mode", 1) == b"\xff"
    assert cmd(x, 0xE2, 0, 0, 0, 1, 0) == b"\xff"
    assert cmd(x, 0xE1, 0xFF, 8, 0, *struct.pack("<I", addr(x, "u_f"))) == bytes((0xFE, ERR_OUT_OF_RANGE))
    assert w("u_f", 4) == b"\xff"
    assert cmd(x, 0xE2, 0, 0, 0, 0, 1) == b"\xff"
    assert cmd(x, 0xE1, 0xFF, 4, 0, *struct.pack("<I", addr(x, "u_f"))) == bytes((0xFE, ERR_DAQ_CONFIG))  # 8 > 7 bytes
    assert cmd(x, 0xDE, 2, 0, 0) == bytes((0xFE, ERR_DAQ_CONFIG))        # no event yet
    assert cmd(x, 0xE0, 0x00, 0, 0, 1, 0, 1, 0) == bytes((0xFE, ERR_OUT_OF_RANGE))  # event 1: none
    assert cmd(x, 0xE0, 0x02, 0, 0, 0, 0, 1, 0) == bytes((0xFE, 0x27))   # STIM: ERR_MODE_NOT_VALID
    assert cmd(x, 0xE0, 0x00, 0, 0, 0, 0, 2, 0) == b"\xff"               # event 0, every 2nd step
    assert cmd(x, 0xDE, 2, 0, 0) == b"\xff\x00"                           # selected; first PID 0
    assert x.sample(1, Inputs(), Outputs()) == []                         # not started yet
    assert cmd(x, 0xDD, 1) == b"\xff"
    assert cmd(x, 0xFD)[1] & 0x40                                        # GET_STATUS: DAQ running
    assert cmd(x, 0xD6) == bytes((0xFE, 0x11))                           # FREE_DAQ while running: ERR_DAQ_ACTIVE
    dtos = [x.sample(k, Inputs(), Outputs(u_f=0.5, ecu_mode=1)) for k in (2, 3, 4)]
    assert dtos[1] == []                                                  # prescaler 2
    assert dtos[0] == [bytes((0,)) + struct.pack("<IB", 2, 1), bytes((1,)) + struct.pack("<f", 0.5)]
    assert dtos[2][0] == bytes((0,)) + struct.pack("<IB", 4, 1)
    assert cmd(x, 0xDD, 0) == b"\xff" and x.sample(5, Inputs(), Outputs()) == []


# -- pyxcp against the ECU's runtime ----------------------------------------------------


def _session_module():
    spec = importlib.util.spec_from_file_location("xcp_session", Path(__file__).resolve().parents[2] / "scripts" /
                                                  "xcp_session.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _pyxcp_app(k_xcp: bytes | None = None):
    from pyxcp.config import create_application_from_config, set_application

    codec = default_codec()
    general = {"disable_error_handling": True}
    if k_xcp is not None:
        general["seed_n_key_function"] = _session_module().seed_n_key(k_xcp)
    app = create_application_from_config({"Transport": {"CAN": {
        "can_id_master": codec["XCP_Cmd"].frame_id, "can_id_slave": codec["XCP_Res"].frame_id,
        "max_dlc_required": True}}, "General": general})
    app.transport.timeout = 1.0
    set_application(app)   # pyxcp's global (its DAQ processor asks for it; otherwise it parses sys.argv)
    return app


def _serve(ch: str, stop: threading.Event, x) -> None:
    """The slave on a python-can bus, a 10 ms event every 2 ms (what EcuRuntime does between and after steps)."""
    codec = default_codec()
    cmd_id, res_id = codec["XCP_Cmd"].frame_id, codec["XCP_Res"].frame_id
    bus = can.Bus(interface="virtual", channel=ch)
    k, t = 0, time.monotonic()
    try:
        while not stop.is_set():
            m = bus.recv(0.0005)
            if m is not None and m.arbitration_id == cmd_id:
                for p in x.command(bytes(m.data)):
                    bus.send(can.Message(arbitration_id=res_id, data=p.ljust(8, b"\0"), is_extended_id=False))
            if time.monotonic() - t > 0.002:
                t, k = time.monotonic(), k + 1
                x.apply_pending(k)
                out = Outputs(u_f=0.5, torque_cmd_front_nm=k * 0.25, torque_cmd_rear_nm=-k * 0.5, ecu_mode=1)
                for p in x.sample(k, Inputs(), out):
                    bus.send(can.Message(arbitration_id=res_id, data=p.ljust(8, b"\0"), is_extended_id=False))
    finally:
        bus.shutdown()


def test_pyxcp_uploads_downloads_measures_and_gets_the_standard_errors():
    pytest.importorskip("pyxcp")
    from pyxcp.daq_stim import DaqList, DaqOnlinePolicy
    from pyxcp.master import Master
    from pyxcp.types import XcpResponseError

    em = EnergyManager(CAL, "BM13")
    x = ecu_slave(em, clock=Clock())
    lay = x.layout
    ch = f"xcp-{time.monotonic_ns()}"
    stop = threading.Event()
    th = threading.Thread(target=_serve, args=(ch, stop, x), daemon=True)
    th.start()
    samples: list = []

    class Collect(DaqOnlinePolicy):
        def on_daq_list(self, n, ts0, ts1, payload):
            samples.append(payload)

    session = _session_module()
    app = _pyxcp_app(DEV_XCP_KEY)
    names = ("tick", "u_f", "torque_cmd_front_nm", "torque_cmd_rear_nm")
    # 4 FLOAT32/ULONG signals are 4 DTOs a cycle: every 3rd step keeps them within the DAQ budget (5 % of the bus)
    policy = Collect([DaqList(name="em", event_num=0, stim=False, enable_timestamps=False, priority=0, prescaler=3,
                              measurements=[(n, lay.by_name[n].address, 0, "U32" if n == "tick" else "F32")
                                            for n in names])])
    a = lay.by_name["BM13.alpha_nm"].address
    bus = can.Bus(interface="virtual", channel=ch)
    try:
        with Master("can", config=app, policy=policy, transport_layer_interface=bus) as m:
            m.connect()
            assert m.slaveProperties.byteOrder == "INTEL" and m.slaveProperties.maxCto == 8
            assert m.identifier(0x01) == lay.epk
            m.setMta(a)
            assert struct.unpack("<dd", m.fetch(16)) == (40.0, 10.0)
            assert m.getStatus().resourceProtectionStatus.calpag    # locked until seed & key
            session.unlock(m)
            st = m.getStatus().resourceProtectionStatus
            assert not st.calpag and not st.daq
            policy.setup()
            policy.start()
            t_end = time.monotonic() + 30   # the samples, not a fixed sleep: beside a second job the serving thread runs late
            while len(samples) <= 50 and time.monotonic() < t_end:
                time.sleep(0.05)
            m.setMta(a)
            m.download(struct.pack("<d", 22.5)[:6])
            m.download(struct.pack("<d", 22.5)[6:])
            m.setMta(a)
            m.download(struct.pack("<d", 600.0)[:6])
            with pytest.raises(XcpResponseError) as e:
                m.download(struct.pack("<d", 600.0)[6:])
            assert str(e.value.get_error_code()) == "ERR_OUT_OF_RANGE"
            for where, n, code in ((0x100, 1, "ERR_ACCESS_DENIED"), (lay.by_name["u_f"].address, 4, "ERR_WRITE_PROTECTED")):
                m.setMta(where)
                with pytest.raises(XcpResponseError) as e:
                    m.download(bytes(n))
                assert str(e.value.get_error_code()) == code
            m.setMta(a)
            assert struct.unpack("<d", m.fetch(8)) == (22.5,)
            time.sleep(0.1)
            policy.stop()
            m.disconnect()
    finally:
        stop.set()
        th.join(timeout=5)
        bus.shutdown()
    assert em.design.alpha_nm == 22.5
    assert len(samples) > 50
    for tick, u_f, front, rear in samples:   # each sample is one step's: the values that step wrote
        assert (u_f, front, rear) == (0.5, tick * 0.25, -tick * 0.5)
    ticks = [s[0] for s in samples]
    assert ticks == sorted(ticks) and len(set(ticks)) == len(ticks)


def test_the_a2l_parses_with_pya2ldb_and_says_what_the_image_holds(tmp_path):
    pya2l = pytest.importorskip("pya2l")
    from pya2l import model

    from firmware_py.xcp.a2l import a2l_text
    from firmware_py.xcp.image import Layout

    lay = Layout(CAL)
    p = tmp_path / "em.a2l"
    p.write_text(a2l_text(lay), encoding="ascii")
    s = pya2l.import_a2l(str(p), in_memory=True, progress_bar=False, loglevel="ERROR")
    assert s.query(model.ModPar).one().epk.identifier == lay.epk
    chars = {c.name: c for c in s.query(model.Characteristic).all()}
    axes = {c.name: c for c in s.query(model.AxisPts).all()}
    meas = {m.name: m for m in s.query(model.Measurement).all()}
    layouts = {r.name: r for r in s.query(model.RecordLayout).all()}
    assert set(chars) | set(axes) == {it.name for it in lay.cal_items}
    assert set(meas) == {it.name for it in lay.meas_items}
    for it in lay.cal_items:
        c = chars.get(it.name) or axes[it.name]
        assert (c.address, c.lowerLimit, c.upperLimit) == (it.address, it.lo, it.hi), it.name
        if it.kind != "AXIS_PTS":
            assert c.type == it.kind and layouts[c.deposit].fnc_values.datatype == it.dtype
    for it in lay.meas_items:
        m = meas[it.name]
        assert (m.ecu_address.address, m.datatype, m.lowerLimit, m.upperLimit) == (it.address, it.dtype, it.lo, it.hi)
    bm13 = chars["BM13.alpha_nm"]
    assert bm13.type == "VALUE" and bm13.conversion == "CM_Nm"
    m = chars["split.recuperation.V260_Tf20_Tr140"]
    assert [a.axis_pts_ref.axisPoints for a in m.axis_descr] == ["split.recuperation.torque_nm",
                                                                "split.recuperation.speed_rpm"]
    # the values at those addresses are the calibration's
    it = lay.by_name["split.recuperation.V260_Tf20_Tr140"]
    off = it.address - CAL_BASE
    got = np.frombuffer(bytes(lay.reference[off:off + it.size]), "<f8").reshape(it.shape)
    assert np.array_equal(got, CAL.motor_map.recuperation.u_f[:, :, 0, 0, 3])


def test_the_pedal_map_stays_rising(ecu):
    em, x = ecu
    it = x.layout.by_name["pedal.torque_fraction"]
    assert download(x, it.address, struct.pack("<d", 0.9))[-1] == bytes((0xFE, ERR_OUT_OF_RANGE))   # torque at 0 %
    assert download(x, it.address + 8, struct.pack("<d", 0.4))[-1] == bytes((0xFE, ERR_OUT_OF_RANGE))  # 40 % at 2 %
    assert download(x, it.address + 8, struct.pack("<d", 0.03))[-1] == b"\xff"
    x.apply_pending(1)
    assert em.pedal_y[1] == 0.03


def test_a_hostile_master_gets_answers_never_an_exception_nor_a_value_outside_its_limits():
    """Any sequence of up to 8-byte packets (the frames a node on the bus could send): every answer is
    one packet of at most 8 bytes, and whatever took effect lies within the A2L's limits."""
    from hypothesis import given, settings
    from hypothesis import strategies as st

    em = EnergyManager(CAL, "BM13")
    x = ecu_slave(em, clock=Clock())
    lay = x.layout
    hot = [lay.by_name[n].address for n in ("BM13.alpha_nm", "strategy.active", "derating.stator_start_c")]
    pid = st.sampled_from([0xFF, 0xFE, 0xFD, 0xFA, 0xF6, 0xF5, 0xF4, 0xF0, 0xEB, 0xEA, 0xE4, 0xE2, 0xE1, 0xE0, 0xDE,
                           0xDD, 0xDA, 0xD9, 0xD7, 0xD6, 0xD5, 0xD4, 0xD3]) | st.integers(0, 255)
    mta = st.sampled_from(hot).map(lambda a: bytes((0xF6, 0, 0, 0)) + struct.pack("<I", a))
    packet = mta | st.builds(lambda p, rest: bytes((p,)) + rest, pid, st.binary(max_size=7))

    @settings(max_examples=300, deadline=None)
    @given(st.lists(packet, max_size=40), st.integers(0, 3))
    def run(packets, mode):
        if not x.connected:
            x.command(bytes((0xFF, 0)))
            unlock(x, 0x01)
            unlock(x, 0x04)
        for p in packets:
            for r in x.command(p):
                assert 1 <= len(r) <= 8 and r[0] in (0xFF, 0xFE)
            x.apply_pending(1)
            for dto in x.sample(1, Inputs(), Outputs(ecu_mode=mode)):
                assert 1 <= len(dto) <= 8
        for it in lay.cal_items:
            v = lay.value(x.effective, it)
            assert np.all(np.isfinite(v)) and np.all((v >= it.lo) & (v <= it.hi)), it.name
        assert 0.0 <= em.design.alpha_nm <= 500.0 and em.derating.stator_start_c < em.derating.stator_zero_c

    run()
