"""A communication matrix handed over with --dbc is hostile until checked (dbc/__init__.py, dbc/codec.py).

Every crafted DBC below is the shipped dbc/opener.dbc with one text edit. Each is refused in one
line naming what is wrong, with exit 2, quickly - by the loader, the codec or the rig's check - or,
for Motorola signals, supported bit-exactly (against cantools). Hypothesis mutates the DBC text
(hostile numbers, lost and doubled lines, flipped byte orders, junk) and builds random Intel/Motorola
layouts; one child process runs under a memory cap.
"""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import cantools
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dbc import MAX_DBC_BYTES, DbcError, load_database
from dbc.codec import RIG_MESSAGES, RIG_PLANT_NODES, Codec, check_rig, load_codec, load_rig_codec
from dbc.common.errors import OpenerError
from dbc.lockstep import HELLO_TICK, ack_data, read_ack, read_sync, sync_data
from vehicle_sim.commands import main

ROOT = Path(__file__).resolve().parents[2]
# The refusals of the E2E layout and of everything else a DBC can get wrong are made on the matrix
# as it was before authentication (E2E on every protected message): the codec still runs such a
# matrix. The SecOC layout's own refusals are tests/dbc/test_secoc.py's.
BASE = (ROOT / "tests" / "data" / "opener_e2e_only.dbc").read_text()
TICK_LE = ' SG_ tick : 12|32@1+ (1,0) [0|4294967295] "" EM\n SG_ sync_flags : 44|8@1+'
BASE_MESSAGES = BASE.count("\nBO_ ")
NO_IDS = "\n".join(line for line in BASE.splitlines() if not line.startswith('BA_ "E2EDataId" BO_'))


def _sub(old: str, new: str, count: int = 1) -> str:
    assert old in BASE, old
    return BASE.replace(old, new, count)


# name -> (DBC text, a fragment of the one-line refusal)
REFUSED = {
    "missing message": (_sub("BO_ 512 EM_TorqueCmd: 6 EM", "BO_ 512 EM_TorqueCommand: 6 EM"),
                        "missing: EM_TorqueCmd"),
    "missing signal": (_sub(" SG_ u_f : 12|7@1+", " SG_ u_front : 12|7@1+"), "missing: u_f"),
    "scale 0": (_sub("(0.025,0) [0|102.375]", "(0,0) [0|102.375]"), "scale 0"),
    "scale 1e999 (inf)": (_sub("(0.025,0) [0|102.375]", "(1e999,0) [0|102.375]"), "scale inf"),
    "offset -1e999": (_sub("(0.025,0) [0|102.375]", "(0.025,-1e999) [0|102.375]"), "offset -inf"),
    "minimum inf": (_sub("(0.025,0) [0|102.375]", "(0.025,0) [0|1e999]"), "maximum inf"),
    "min > max": (_sub("[0|102.375]", "[200|102.375]"), "minimum 200 is above maximum 102.375"),
    "64-byte message": (_sub("BO_ 288 INV_F_Status: 8 INV_F", "BO_ 288 INV_F_Status: 64 INV_F"),
                        "INV_F_Status is 64 bytes long: the rig runs classic CAN"),
    "9-byte message": (_sub("BO_ 288 INV_F_Status: 8 INV_F", "BO_ 288 INV_F_Status: 9 INV_F"), "classic CAN"),
    "signal of 999999999 bits": (_sub(" SG_ tick : 12|32@1+", " SG_ tick : 12|999999999@1+"),
                                 "tick is 999999999 bits long"),
    "long signal behind a comment": (_sub(" SG_ tick : 12|32@1+", " SG_ tick : 12|// 32\n999999999@1+"),
                                     "tick is 999999999 bits long"),
    "long signal across lines": (_sub(" SG_ tick : 12|32@1+", " SG_\ntick\n:\n12\n|\n999999999\n@1+"),
                                 "tick is 999999999 bits long"),
    "long multiplexed signal": (_sub(" SG_ sync_flags : 44|8@1+", " SG_ sync_flags m0 : 44|99999@1+"), "99999 bits"),
    "a 400-digit scale": (_sub("(0.025,0) [0|102.375]", "(" + "9" * 400 + ",0) [0|102.375]"),
                          "scale <a 401-digit number>"),
    "a 400-digit minimum": (_sub("(0.025,0) [0|102.375]", "(0.025,0) [-" + "9" * 400 + "|0]"), "minimum -<a 401-digit"),
    "a 5000-digit data id": (_sub('BA_ "E2EDataId" BO_ 16 4112;', 'BA_ "E2EDataId" BO_ 16 ' + "9" * 5000 + ";"),
                             "E2EDataId <a 5001-digit number>"),
    "a 5000-digit signal length": (_sub(" SG_ tick : 12|32@1+", " SG_ tick : 12|" + "9" * 5000 + "@1+"),
                                   "tick is 99999999"),
    "a 5000-digit frame id": (_sub("BO_ 16 SIM_Sync: 7 SIM", "BO_ " + "9" * 5000 + " SIM_Sync: 7 SIM"), "malformed DBC"),
    "signal of 65 bits": (_sub(" SG_ tick : 12|32@1+", " SG_ tick : 12|65@1+"), "65 bits long"),
    "start bit outside": (_sub(" SG_ tick : 12|32@1+", " SG_ tick : 999999999|32@1+"), "starts at bit 999999999"),
    "message of 999999999 bytes": (_sub("BO_ 16 SIM_Sync: 7 SIM", "BO_ 16 SIM_Sync: 999999999 SIM"), "999999999 bytes"),
    "SG_MUL_VAL_ range of 2^32": (BASE + "\nSG_MUL_VAL_ 16 tick sync_flags 0-4294967295;\n", "SG_MUL_VAL_"),
    "no data ids": (NO_IDS, "SIM_Sync: has e2e_crc/e2e_counter signals but no E2EDataId"),
    "data id > 16 bits": (_sub('BA_ "E2EDataId" BO_ 16 4112;', 'BA_ "E2EDataId" BO_ 16 99999999999;'),
                          "E2EDataId 99999999999 is not a 16-bit data id"),
    "data id twice": (_sub('BA_ "E2EDataId" BO_ 17 4113;', 'BA_ "E2EDataId" BO_ 17 4112;'), "the same E2EDataId 4112"),
    "data id without layout": (_sub('BA_ "GenMsgCycleTime" BO_ 530 1000;',
                                    'BA_ "GenMsgCycleTime" BO_ 530 1000;\nBA_ "E2EDataId" BO_ 530 999;'),
                               "E2EDataId 999 but no e2e_crc/e2e_counter"),
    "counter without crc": (_sub(' SG_ e2e_crc : 0|8@1+ (1,0) [0|255] "" EM\n SG_ e2e_counter : 8|4@1+ (1,0) [0|15] "" EM\n'
                                 ' SG_ accel', ' SG_ e2e_counter : 8|4@1+ (1,0) [0|15] "" EM\n SG_ accel'),
                             "e2e_crc is missing"),
    "crc not byte 0": (_sub(' SG_ e2e_crc : 0|8@1+ (1,0) [0|255] "" EM\n SG_ e2e_counter : 8|4@1+ (1,0) [0|15] "" EM\n'
                            ' SG_ accel', ' SG_ e2e_counter : 0|4@1+ (1,0) [0|15] "" EM\n SG_ e2e_crc : 4|8@1+ (1,0) '
                                          '[0|255] "" EM\n SG_ accel'), "e2e_crc must be byte 0"),
    "2-bit counter": (_sub(' SG_ e2e_counter : 8|4@1+ (1,0) [0|15] "" EM\n SG_ accel',
                           ' SG_ e2e_counter : 8|2@1+ (1,0) [0|3] "" EM\n SG_ accel'), "4 unsigned bits"),
    "duplicate frame id": (_sub("BO_ 321 BMS_Limits", "BO_ 320 BMS_Limits").replace(
        'BA_ "GenMsgCycleTime" BO_ 321 100;\nBA_ "E2EDataId" BO_ 321 4417;\n', ""), "the same frame id 0x140"),
    "duplicate name": (_sub("BO_ 531 EM_Diag", "BO_ 531 EM_Timing"), "two messages are named EM_Timing"),
    "extended id": (_sub("BO_ 531 EM_Diag", "BO_ 2147484179 EM_Diag"), "extended (29-bit) frame id 0x213"),
    "standard id > 11 bits": (_sub("BO_ 531 EM_Diag", "BO_ 4000 EM_Diag"), "more than 11 bits"),
    "GenSigSNA of 400 digits": (_sub('BA_ "GenSigSNA" SG_ 256 accel_pedal_pct 4095;',
                                     'BA_ "GenSigSNA" SG_ 256 accel_pedal_pct 1e400;'), "is not a raw value"),
    "GenSigSNA outside the bits": (_sub('BA_ "GenSigSNA" SG_ 256 accel_pedal_pct 4095;',
                                        'BA_ "GenSigSNA" SG_ 256 accel_pedal_pct 4096;'), "GenSigSNA 4096"),
    "cycle time of 99999999 ms": (_sub('BA_ "GenMsgCycleTime" BO_ 16 10;', 'BA_ "GenMsgCycleTime" BO_ 16 99999999;'),
                                  "GenMsgCycleTime 99999999"),
    "float signal": (BASE + "\nSIG_VALTYPE_ 256 accel_pedal_pct : 1;\n", "float signals are not supported"),
    "multiplexed signal": (_sub(" SG_ sync_flags : 44|8@1+", " SG_ sync_flags M : 44|8@1+"), "multiplexed"),
    "16-bit tick": (_sub(TICK_LE, ' SG_ tick : 12|16@1+ (1,0) [0|65535] "" EM\n SG_ sync_flags : 44|8@1+'),
                    "the lock-step protocol needs"),
    "tick with a scale": (_sub(TICK_LE, ' SG_ tick : 12|32@1+ (2,0) [0|4294967295] "" EM\n SG_ sync_flags : 44|8@1+'),
                          "signal tick: carries"),
    "input sent by the EM": (_sub("BO_ 256 VEH_Pedals: 5 VEHICLE", "BO_ 256 VEH_Pedals: 5 EM"),
                             "VEH_Pedals is sent by EM"),
    "command sent by the plant": (_sub("BO_ 512 EM_TorqueCmd: 6 EM", "BO_ 512 EM_TorqueCmd: 6 VEHICLE"),
                                  "EM_TorqueCmd is sent by VEHICLE"),
    "overlapping signals": (_sub(" SG_ torque_cmd_rear_nm : 26|14@1-", " SG_ torque_cmd_rear_nm : 20|14@1-"),
                            "malformed DBC"),
    "syntax": (_sub("BO_ 512 EM_TorqueCmd: 6 EM", "BO_ 512 EM_TorqueCmd: six EM"), "malformed DBC"),
}
MOTOROLA_TICK = _sub(TICK_LE, ' SG_ tick : 23|32@0+ (1,0) [0|4294967295] "" EM\n SG_ sync_flags : 48|8@1+')
NO_E2E = "\n".join(line for line in NO_IDS.splitlines() if "e2e_" not in line)


def _write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / (name.replace(" ", "_").replace("/", "_") + ".dbc")
    p.write_text(text, encoding="cp1252")
    return p


def _main(argv: list[str], capsys) -> tuple[int, str, float]:
    """opener in this process: (exit status, stderr, seconds)."""
    t0 = time.monotonic()
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse's own usage errors
        rc = exc.code
    return rc, capsys.readouterr().err, time.monotonic() - t0


def _one_line(err: str, *fragments: str) -> None:
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    for f in fragments:
        assert f in lines[0], lines[0]


# -- each concrete attack --------------------------------------------------------------------------
@pytest.mark.parametrize("name", list(REFUSED))
def test_each_crafted_dbc_is_refused_in_one_line(tmp_path, name):
    text, says = REFUSED[name]
    p = _write(tmp_path, name, text)
    t0 = time.process_time()
    with pytest.raises(DbcError) as exc:
        load_rig_codec(p)
    assert time.process_time() - t0 < 5
    msg = str(exc.value)
    assert "\n" not in msg and str(p) in msg and says in msg, msg
    assert len(msg) < 600, msg


RUN_CASES = ["missing message", "scale 0", "64-byte message", "no data ids", "duplicate frame id", "extended id",
             "16-bit tick", "signal of 999999999 bits"]


@pytest.mark.parametrize("name", RUN_CASES)
def test_opener_run_refuses_a_bad_dbc_at_start(tmp_path, capsys, name):
    text, says = REFUSED[name]
    p = _write(tmp_path, name, text)
    log = tmp_path / "run.mcap"
    rc, err, dt = _main(["run", "--cycle", "nedc", "--duration", "1", "--embedded", "--dbc", str(p), "--log", str(log)],
                        capsys)
    assert rc == 2 and dt < 10, (rc, dt, err)
    _one_line(err, "opener run: error:", str(p), says)
    assert not log.exists()  # nothing was started


ANALYZE_CASES = ["scale 0", "64-byte message", "duplicate name", "float signal", "start bit outside", "syntax"]


@pytest.mark.parametrize("name", ANALYZE_CASES)
def test_opener_analyze_refuses_a_bad_dbc_before_reading_a_log(tmp_path, capsys, name):
    text, says = REFUSED[name]
    p = _write(tmp_path, name, text)
    rc, err, dt = _main(["analyze", str(tmp_path / "no.mcap"), "--dbc", str(p), "--out", str(tmp_path / "a")], capsys)
    assert rc == 2 and dt < 10, (rc, dt, err)
    _one_line(err, "opener analyze: error:", says)


def test_analyze_refuses_a_dbc_without_the_analysed_signals(tmp_path, capsys):
    p = _write(tmp_path, "nospeed", _sub(" SG_ vehicle_speed_kmh :", " SG_ speed_kmh :"))
    rc, err, _ = _main(["analyze", str(tmp_path / "no.mcap"), "--dbc", str(p)], capsys)
    assert rc == 2
    _one_line(err, "VEH_Dynamics.vehicle_speed_kmh")


def test_the_ecu_and_plant_processes_refuse_it_too(tmp_path, capsys):
    p = _write(tmp_path, "scale0", REFUSED["scale 0"][0])
    for argv, prog in ((["ecu", "--dbc", str(p), "-i", "virtual", "-c", "h13"], "ecu: error:"),
                       (["sim", "--cycle", "nedc", "--dbc", str(p), "-i", "virtual", "-c", "h13"], "sim: error:")):
        rc, err, dt = _main(argv, capsys)
        assert rc == 2 and dt < 10, (argv, rc, err)
        _one_line(err, prog, "scale 0")


# -- files that are not a DBC to read ---------------------------------------------------------------
def test_size_cap_and_non_regular_files(tmp_path):
    big = tmp_path / "big.dbc"
    big.write_text(BASE + " " * (MAX_DBC_BYTES + 1 - len(BASE)))
    with pytest.raises(DbcError, match=f"more than a DBC file may have \\({MAX_DBC_BYTES} bytes\\)"):
        load_database(big)
    with pytest.raises(DbcError, match="not a regular file"):
        load_database(tmp_path)
    with pytest.raises(DbcError, match="not a regular file"):
        load_database("/dev/zero")  # reads forever: never opened
    fifo = tmp_path / "fifo.dbc"
    os.mkfifo(fifo)
    with pytest.raises(DbcError, match="not a regular file"):
        load_database(fifo)  # would block on open
    with pytest.raises(DbcError, match="no such DBC file"):
        load_database(tmp_path / "missing.dbc")


def test_the_prescan_reads_strings_and_comments_as_cantools_does(tmp_path):
    """Numbers inside a comment string or a // comment are not a frame: such a file still loads."""
    text = _sub('CM_ BU_ EM "The energy manager under test."', 'CM_ BU_ EM "SG_ x : 0|99999999@1+ BO_ 1 X: 99999 //"')
    text += "\n// SG_ y : 0|99999999@1+ and BO_ 2 Y: 99999\n"
    assert len(load_codec(_write(tmp_path, "comments", text)).messages) == BASE_MESSAGES


def test_undecodable_bytes_read_as_cantools_reads_them(tmp_path):
    p = tmp_path / "bytes.dbc"
    p.write_bytes(BASE.encode("cp1252").replace(b"under test", b"under \x81\x8d test"))  # not cp1252: replaced
    assert len(Codec(load_database(p)).messages) == BASE_MESSAGES


# -- what is supported: Motorola, and a matrix without E2E ------------------------------------------
def test_a_motorola_tick_runs_the_lockstep_protocol(tmp_path):
    codec, warnings = load_rig_codec(_write(tmp_path, "motorola", MOTOROLA_TICK))
    assert len(warnings) == 1 and "authenticates no message" in warnings[0]  # the E2E-only matrix
    assert codec["SIM_Sync"].signals[2].byte_order == "big_endian"
    ref = cantools.database.load_string(MOTOROLA_TICK, database_format="dbc").get_message_by_name("SIM_Sync")
    for tick in (0, 1, 0x12345678, HELLO_TICK):
        data = sync_data(codec, tick, 1)
        assert read_sync(codec, data) == (tick, 1)
        assert ref.decode(data)["tick"] == tick  # the same bits cantools reads
        assert read_ack(codec, ack_data(codec, tick, 2)) == (tick, 2)


def test_a_dbc_without_any_e2e_runs_with_one_warning_line(tmp_path, capsys, monkeypatch):
    p = _write(tmp_path, "noe2e", NO_E2E)
    codec, warnings = load_rig_codec(p)
    assert not codec.protected and len(warnings) == 1 and "no E2E-protected message" in warnings[0]
    from vehicle_sim.commands import run as run_cmd

    class StartedError(OpenerError):
        pass

    def started(cfg, stop, log=print, **kw):
        raise StartedError("the run would start here")

    monkeypatch.setattr(run_cmd.session, "run", started)
    rc, err, _ = _main(["run", "--cycle", "nedc", "--duration", "1", "--embedded", "--dbc", str(p),
                        "--log", str(tmp_path / "x.mcap")], capsys)
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 2, err
    assert lines[0].startswith("opener run: warning: the DBC has no E2E-protected message")
    assert "the run would start here" in lines[1]


def test_rig_messages_are_what_the_code_uses_by_name():
    from firmware_py.core.calibration import load_calibration
    from firmware_py.core.signals import INPUT_FIELDS, OUTPUT_FIELDS
    from vehicle_sim.node.can_node import PLANT_NODES

    assert tuple(RIG_PLANT_NODES) == tuple(PLANT_NODES)
    inputs = {s for side, sigs in RIG_MESSAGES.values() if side == "plant" for s in sigs}
    assert inputs == set(INPUT_FIELDS) - {"supervision_mode", "front_stator_valid", "rear_stator_valid"}
    for name in ("EM_TorqueCmd", "EM_Status"):
        assert set(RIG_MESSAGES[name][1]) <= set(OUTPUT_FIELDS)
    sup = load_calibration().ecu.supervision
    assert set(sup.safe_stop) | set(sup.substitute) == {n for n, (side, _) in RIG_MESSAGES.items() if side == "plant"}
    assert check_rig(load_codec()) == []  # the shipped matrix passes, protected


# -- hypothesis: random Intel/Motorola layouts, bit-exact against cantools -------------------------
def _motorola_bits(start: int, length: int) -> list[int]:
    """The frame bits (DBC numbering) of a big-endian signal, walked as the DBC format defines it."""
    out, bit = [], start
    for _ in range(length):
        out.append(bit)
        bit = bit + 15 if bit % 8 == 0 else bit - 1
    return out


@st.composite
def layouts(draw):
    size = draw(st.integers(1, 8))
    used: set[int] = set()
    sigs = []
    for i in range(draw(st.integers(1, 6))):
        motorola = draw(st.booleans())
        length = draw(st.integers(1, 8 * size))
        start = draw(st.integers(0, 8 * size - 1))
        bits = _motorola_bits(start, length) if motorola else list(range(start, start + length))
        if any(b >= 8 * size for b in bits) or used & set(bits):
            continue
        used |= set(bits)
        scale = draw(st.sampled_from([1, 0.5, 0.01, 0.1, 2, -0.25, 10]))
        offset = draw(st.sampled_from([0, -40, 5.5, 100]))
        sigs.append(f' SG_ s{i} : {start}|{length}@{0 if motorola else 1}{draw(st.sampled_from("+-"))} '
                    f'({scale},{offset}) [0|0] "" B')
    if not sigs:
        sigs.append(' SG_ s0 : 0|1@1+ (1,0) [0|0] "" B')
    return f'VERSION ""\nNS_ :\nBS_:\nBU_: A B\nBO_ 100 M: {size} A\n' + "\n".join(sigs) + "\n"


@settings(max_examples=150, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(layouts(), st.data())
def test_codec_matches_cantools_bit_exactly_in_both_byte_orders(text, data):
    db = cantools.database.load_string(text, database_format="dbc", strict=True)
    ref = db.get_message_by_name("M")
    m = Codec(db)["M"]
    frame = data.draw(st.binary(min_size=ref.length, max_size=ref.length))
    want = ref.decode(frame, decode_choices=False)
    got = m.decode(frame)
    assert set(got) == set(want)
    for k, v in want.items():  # the same float arithmetic; > 53-bit raws may round differently (int vs float)
        assert got[k] == v or math.isclose(got[k], v, rel_tol=1e-15), (k, got[k], v)
    if max(s.length for s in ref.signals) > 52:
        return  # a float carries 53 bits: the round trip below is exact only up to there
    covered = int.from_bytes(ref.encode({s.name: 0 for s in ref.signals}, scaling=False, padding=True), "little") ^ \
        ((1 << (8 * ref.length)) - 1)  # the bits no signal covers (padding=True sets them)
    mine = m.encode(got)
    assert mine == ref.encode(want, strict=False)
    assert int.from_bytes(mine, "little") == int.from_bytes(frame, "little") & covered


# -- hypothesis: the shipped text, mutated ----------------------------------------------------------
_LINES = BASE.splitlines()
_HOSTILE_NUMBERS = ["0", "-1", "65", "64", "9", "4294967296", "99999999999999999999", "1e999", "-1e999", "1e-320",
                    "+5", "00007", "2147484179", "3.5", "9" * 400, "9" * 5000, "-" + "9" * 400]


@st.composite
def mutated(draw):
    lines = list(_LINES)
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["number", "delete", "duplicate", "order", "sign", "junk"]))
        i = draw(st.integers(0, len(lines) - 1))
        line = lines[i]
        if op == "number":
            nums = list(re.finditer(r"[+-]?\d+(?:\.\d+)?", line))
            if nums:
                m = nums[draw(st.integers(0, len(nums) - 1))]
                lines[i] = line[:m.start()] + draw(st.sampled_from(_HOSTILE_NUMBERS)) + line[m.end():]
        elif op == "delete":
            del lines[i]
        elif op == "duplicate":
            lines.insert(i, line)
        elif op == "order":
            lines[i] = line.replace("@1", "@0") if "@1" in line else line.replace("@0", "@1")
        elif op == "sign":
            lines[i] = line.replace("+ (", "- (") if "+ (" in line else line.replace("- (", "+ (")
        else:
            lines.insert(i, draw(st.text(alphabet=' BOSG_:|@+-()[],;"0123456789abcXYZ\t', max_size=40)))
        if not lines:
            lines = [""]
    return "\n".join(lines)


@settings(max_examples=60, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(mutated())
def test_a_mutated_dbc_loads_or_is_refused_in_one_line(tmp_path_factory, text):
    p = tmp_path_factory.mktemp("mut") / "m.dbc"
    p.write_text(text, encoding="cp1252", errors="replace")
    t0 = time.process_time()
    try:
        codec = load_codec(p)
        check_rig(codec)
    except OpenerError as exc:
        assert "\n" not in str(exc) and len(str(exc)) < 800, str(exc)
        return
    finally:
        assert time.process_time() - t0 < 5
    for m in codec.messages:  # what loaded encodes and decodes without raising
        data = m.encode(dict.fromkeys(m.signal_names, math.nan), 3)
        assert len(data) == m.length and set(m.decode(data)) == set(m.signal_names)


# -- a child under a memory cap ---------------------------------------------------------------------
MEMORY_CAP = 512 << 20   # the whole opener run process, python + numpy + cantools, refusing its DBC


def test_hostile_dbcs_in_a_child_with_a_memory_cap(tmp_path):
    """cantools alone spends > 1 GiB and minutes on a 999999999-bit signal (it builds the bit
    pattern); the pre-scan refuses it first. One opener run, then the loader over the rest."""
    files = {k: _write(tmp_path, k, REFUSED[k][0]) for k in ("signal of 999999999 bits", "message of 999999999 bytes",
                                                            "start bit outside", "SG_MUL_VAL_ range of 2^32",
                                                            "long signal behind a comment", "long signal across lines")}
    cap = (f"import resource, sys; resource.setrlimit(resource.RLIMIT_AS, ({MEMORY_CAP}, {MEMORY_CAP})); "
           f"sys.path.insert(0, {str(ROOT)!r}); ")
    env = dict(os.environ, PYTHONPATH=str(ROOT), OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    first = str(files.pop("signal of 999999999 bits"))
    p = subprocess.run([sys.executable, "-c", cap + "from vehicle_sim.commands import main; "
                        f"sys.exit(main(['run', '--cycle', 'nedc', '--duration', '1', '--dbc', {first!r}]))"],
                       capture_output=True, text=True, timeout=60, env=env, cwd=tmp_path)
    assert p.returncode == 2, p.stderr
    _one_line(p.stderr, "tick is 999999999 bits long")
    loop = ("from dbc import load_database\nfrom dbc.common.errors import OpenerError\n"
            f"for f in {[str(f) for f in files.values()]!r}:\n"
            "    try:\n        load_database(f); print('loaded')\n"
            "    except OpenerError as e:\n        print('refused', e)\n")
    q = subprocess.run([sys.executable, "-c", cap + "\n" + loop], capture_output=True, text=True, timeout=60, env=env)
    assert q.returncode == 0 and "Traceback" not in q.stderr, q.stderr
    assert [line.split()[0] for line in q.stdout.splitlines()] == ["refused"] * len(files), q.stdout

