"""dbc/opener.dbc documents itself: another team reads the matrix before any of our code.

Every node, message and signal has a comment; every signal a unit, or a comment that says why it has
none ("No unit: a count." and the like); every enumeration a value table equal to the enum the code
uses; every flag set its bits; the HELLO tick its value. ``problems`` is the check; the tests below
run it on the shipped matrix and on matrices that each lack one of those things, so it can fail.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from dbc import DBC_PATH, load_database
from dbc.codec import load_rig_codec

ROOT = Path(__file__).resolve().parents[2]
TEXT = DBC_PATH.read_text()

# A signal without a unit says what it is instead, in these words ("No unit: <kind>.").
KINDS = ("dimensionless", "a count", "a flag set", "a flag", "an enumeration", "raw bits")
NO_UNIT = re.compile(r"No unit: (" + "|".join(re.escape(k) for k in KINDS) + r")\.")
ENUM_NAME = re.compile(r"_(mode|state|kind)$")


def _code_enums() -> dict[tuple[str, str], dict[int, str]]:
    """(message, signal) -> the value names the code gives each raw value."""
    from dbc.secoc import KIND_NAMES
    from firmware_py.core.signals import ClutchState, EcuMode
    from vehicle_sim.node import signals as plant_signals

    modes = {m.value: m.name.lower() for m in EcuMode}
    motor = {getattr(plant_signals, f"MOTOR_{n}"): name for n, name in
             (("OFF", "off"), ("TORQUE", "torque_control"), ("SPEED", "speed_control"), ("FAULT", "fault"))}
    return {("EM_Status", "ecu_mode"): modes, ("EM_Ack", "ecu_mode"): modes,
            ("CLU_Status", "clutch_state"): {c.value: c.name.lower() for c in ClutchState},
            ("INV_F_Status", "front_motor_state"): motor, ("INV_R_Status", "rear_motor_state"): motor,
            ("SIM_FvSync", "fv_kind"): dict(KIND_NAMES), ("EM_FvSync", "fv_kind"): dict(KIND_NAMES)}


def _flag_bits() -> dict[tuple[str, str], dict[int, str]]:
    """(message, signal) -> bit number -> the name the code gives that bit."""
    from dbc import lockstep
    from firmware_py.core import signals

    def bits(module, prefix):
        return {getattr(module, n).bit_length() - 1: n[len(prefix):] for n in dir(module) if n.startswith(prefix)}
    return {("SIM_Sync", "sync_flags"): bits(lockstep, "FLAG_"), ("EM_Status", "limit_flags"): bits(signals, "LIMIT_")}


def problems(path: Path) -> list[str]:
    """What a reader of the DBC at ``path`` would not find in it, one line each."""
    from dbc.lockstep import HELLO_TICK

    db = load_database(path)
    out = [f"node {n.name}: no comment" for n in db.nodes if not (n.comment or "").strip()]
    enums, flags = _code_enums(), _flag_bits()
    for m in db.messages:
        if not (m.comment or "").strip():
            out.append(f"message {m.name}: no comment")
        for s in m.signals:
            where, c = f"{m.name}.{s.name}", (s.comment or "").strip()
            kind = NO_UNIT.search(c)
            if not c:
                out.append(f"{where}: no comment")
            elif s.unit and kind:
                out.append(f"{where}: unit {s.unit!r} and a comment that says it has none")
            elif not s.unit and not kind:
                out.append(f"{where}: no unit, and the comment does not say why (No unit: {' / '.join(KINDS)}.)")
            k = kind.group(1) if kind else None
            if k == "a flag" and s.length != 1:
                out.append(f"{where}: a flag of {s.length} bits")
            if k == "a flag set" and not re.search(r"\bbit 0\b", c, re.IGNORECASE):
                out.append(f"{where}: a flag set whose comment does not say what bit 0 means")
            for bit, name in flags.get((m.name, s.name), {}).items():
                if not re.search(rf"\bbit {bit} {name}\b", c, re.IGNORECASE):
                    out.append(f"{where}: bit {bit} ({name} in the code) not described")
            enum_like = k == "an enumeration" or ENUM_NAME.search(s.name) or (m.name, s.name) in enums
            if enum_like and not s.choices:
                out.append(f"{where}: an enumeration without a value table (VAL_)")
            if s.choices and k != "an enumeration":
                out.append(f"{where}: a value table, but the comment does not say No unit: an enumeration.")
            want = enums.get((m.name, s.name))
            got = {int(v): str(n) for v, n in (s.choices or {}).items()}
            if want is not None and s.choices and got != want:
                out.append(f"{where}: value table {got} is not the code's {want}")
    if "SIM_Sync" in {m.name for m in db.messages}:
        tick = db.get_message_by_name("SIM_Sync").get_signal_by_name("tick").comment or ""
        if not ("HELLO" in tick and str(HELLO_TICK) in tick and f"{HELLO_TICK:#X}".replace("0X", "0x") in tick):
            out.append(f"SIM_Sync.tick: the HELLO value {HELLO_TICK} ({HELLO_TICK:#x}) not described")
    return out


def _line(start: str) -> str:
    """The shipped DBC's line that starts so, with its newline."""
    (line,) = [x for x in TEXT.splitlines(keepends=True) if x.startswith(start)]
    return line


def _edited(tmp_path: Path, old: str, new: str) -> Path:
    assert TEXT.count(old) == 1, old
    p = tmp_path / "edited.dbc"
    p.write_text(TEXT.replace(old, new))
    return p


def test_the_shipped_matrix_is_documented_and_still_runs_the_rig():
    assert problems(DBC_PATH) == []
    codec, warnings = load_rig_codec()           # the codec still compiles it, and the rig's check passes
    assert warnings == [] and len(codec.messages) == 22


def test_it_is_plain_ascii():
    """cantools reads a DBC as cp1252, editors as UTF-8: only ASCII means the same in both
    (hence 'Delta SOC', 'degC', 'alpha' in the text)."""
    assert DBC_PATH.read_bytes().isascii()


def test_the_matrix_before_the_docs_fails_the_check():
    got = problems(ROOT / "tests" / "data" / "opener_e2e_only.dbc")
    assert "EM_Status.limit_flags: no comment" in got
    assert "EM_Ack.ecu_mode: an enumeration without a value table (VAL_)" in got
    assert "SIM_Sync.tick: the HELLO value 16777215 (0xffffff) not described" in got
    assert len(got) > 80


@pytest.mark.parametrize("old, new, why", [
    (_line("CM_ SG_ 321 charge_limit_kw "), "", "BMS_Limits.charge_limit_kw: no comment"),
    (_line("CM_ BO_ 530 "), "", "message EM_Timing: no comment"),
    ('CM_ BU_ CLUTCH "Front dog clutch actuator."', 'CM_ BU_ CLUTCH ""', "node CLUTCH: no comment"),
    ("spare, 0. dbc/lockstep.py FLAG_STOP, FLAG_RETRY. No unit: a flag set.", "spare, 0. dbc/lockstep.py.",
     "SIM_Sync.sync_flags: no unit, and the comment does not say why"),
    ('SG_ u_f : 12|7@1+ (0.01,0) [0|1.27] ""', 'SG_ u_f : 12|7@1+ (0.01,0) [0|1.27] "%"',
     "EM_Status.u_f: unit '%' and a comment that says it has none"),
    ('VAL_ 17 ecu_mode 0 "init" 1 "normal" 2 "degraded" 3 "safe_stop" ;\n', "",
     "EM_Ack.ecu_mode: an enumeration without a value table"),
    ('VAL_ 25 fv_kind 1 "request" 2 "response" 3 "confirm" 4 "resync" ;',
     'VAL_ 25 fv_kind 1 "request" 2 "response" 3 "confirm" 4 "hint" ;', "EM_FvSync.fv_kind: value table"),
    ("bit 2 DISCHARGE: the BMS", "bit 2 the BMS", "EM_Status.limit_flags: bit 2 (DISCHARGE in the code) not described"),
    ("16777215 (0xFFFFFF, all ones) is HELLO: a new run starts", "all ones is a new run",
     "SIM_Sync.tick: the HELLO value 16777215"),
    ("the EM steps once on them, with now = k x 10 ms (dbc/common/units.py TICK_S). 16777215",
     "the EM steps once on them. No unit: a flag. 16777215", "SIM_Sync.tick: a flag of 24 bits"),
])
def test_a_matrix_that_lacks_one_thing_fails_the_check_naming_it(tmp_path, old, new, why):
    got = problems(_edited(tmp_path, old, new))
    assert len(got) == 1 and got[0].startswith(why), got


def test_cantools_list_shows_the_message_comments_and_value_tables():
    """What another team types first (docs/rig.md, the communication matrix); the signal comments in
    `cantools dump --with-comments`: tests/dbc/test_dbc.py."""
    listed = subprocess.run([sys.executable, "-m", "cantools", "list", "-a", str(DBC_PATH)],
                            capture_output=True, text=True, timeout=60)
    assert listed.returncode == 0, listed.stderr
    assert "Comment[None]: Lock-step: the EM's acknowledgement" in listed.stdout
    assert "Comment[None]: The EM's mode after the step" in listed.stdout and "2: degraded" in listed.stdout
