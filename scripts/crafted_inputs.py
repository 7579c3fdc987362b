"""Crafted bad input for every command that reads a file, a spec or a number: is each refused cleanly?

    python scripts/crafted_inputs.py [--jobs 2] [--only CLASS] [--list] [--verbose]

Writes hostile files of every kind the commands accept (cycle CSVs, plant parameter,
ECU calibration, scenario and course TOML files, DBCs, .npz calibration and predictor
files, MCAP logs) and hostile fault specs and numeric options, runs each through the
command a user would (``python -m vehicle_sim.commands ...``, a fresh interpreter with
its address space capped at MEM_CAP and a TIME_CAP), and prints for each whether it was
refused cleanly: exit status 2, exactly one line on stderr, no traceback, no kill, in
time, and nothing written outside the folder it was told. A few inputs are valid edge
cases and must run (exit 0); they are marked ``ok``.

The last line is the figure: "N of M crafted inputs handled cleanly".
"""

from __future__ import annotations

import argparse
import base64
import os
import resource
import struct
import subprocess
import sys
import tempfile
import time
import zipfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MEM_CAP = 2 << 30   # bytes of address space for each command
TIME_CAP = 90.0     # s: a refusal is immediate; the valid edge cases drive a few seconds

SIM = ["simulate", "--cycle", "nedc", "--duration", "1", "--no-reference"]
RUN = ["run", "--cycle", "nedc", "--duration", "1", "--embedded"]


@dataclass
class Case:
    cls: str
    name: str
    argv: list[str]
    expect: str = "refused"             # "refused" (exit 2, one line), "ok" (exit 0), or "either"
    must_not_exist: list[Path] = field(default_factory=list)


@dataclass
class Outcome:
    case: Case
    ok: bool
    why: str
    seconds: float


def _w(d: Path, name: str, content: str | bytes) -> str:
    p = d / name
    if isinstance(content, str):
        p.write_text(content, encoding="utf-8")
    else:
        p.write_bytes(content)
    return str(p)


# -- cycle CSV ----------------------------------------------------------------------------
def cycle_cases(d: Path, big: bool = True) -> list[Case]:
    sim = lambda f: ["simulate", "--cycle-file", f, "--duration", "1", "--no-reference"]  # noqa: E731
    texts = {
        "empty": "",
        "header only": "time_s,speed_kmh\n",
        "not numbers": "time_s,speed_kmh\na,b\nc,d\n",
        "nan time": "time_s,speed_kmh\n0,0\nnan,10\n2,0\n",
        "inf speed": "time_s,speed_kmh\n0,0\n1,inf\n2,0\n",
        "times decreasing": "time_s,speed_kmh\n0,0\n5,10\n3,10\n",
        "times repeated": "time_s,speed_kmh\n0,0\n1,10\n1,10\n2,0\n",
        "negative speed": "time_s,speed_kmh\n0,0\n1,-50\n2,0\n",
        "speed 1e9 km/h": "time_s,speed_kmh\n0,0\n1,1e9\n2,0\n",
        "last time 1e12 s": "time_s,speed_kmh\n0,0\n1e12,0\n",
        "grade 1e6 %": "time_s,speed_kmh,grade_pct\n0,0,0\n1,10,1e6\n2,0,0\n",
        "missing column": "time_s\n0\n1\n",
        "binary garbage": bytes(range(256)) * 100,
        "utf-16": "time_s,speed_kmh\n0,0\n1,10\n".encode("utf-16"),
        "5000-digit number": "time_s,speed_kmh\n0,0\n1," + "9" * 5000 + "\n",
        "one row": "time_s,speed_kmh\n0,0\n",
    }
    if big:  # tens of MB each: worth a run of this script, not of every test run
        texts["a 50 MB field"] = "time_s,speed_kmh\n0," + "9" * 50_000_000 + "\n"
        texts["3 million rows"] = "time_s,speed_kmh\n" + "".join(f"{i},10\n" for i in range(3_000_000))
    cases = [Case("cycle CSV", n, sim(_w(d, f"cycle_{i}.csv", t))) for i, (n, t) in enumerate(texts.items())]
    cases += [Case("cycle CSV", "a directory", sim(str(d))),
              Case("cycle CSV", "no such file", sim(str(d / "nope.csv"))),
              Case("cycle CSV", "/dev/zero (endless)", sim("/dev/zero")),
              Case("cycle CSV", "valid 3-row cycle", sim(_w(d, "cycle_ok.csv", "time_s,speed_kmh\n0,0\n1,5\n2,0\n")),
                   expect="ok")]
    return cases


# -- TOML files ---------------------------------------------------------------------------
def _shipped(rel: str) -> str:
    return (ROOT / rel).read_text(encoding="utf-8")


def toml_cases(d: Path, big: bool = True) -> list[Case]:
    params = _shipped("vehicle_sim/params/e4wd_prototype.toml")
    ecu = _shipped("firmware_py/cal/ecu.toml")
    course = _shipped("vehicle_sim/data/courses/course1.toml")
    generic = {
        "not TOML": "this is = = not toml [",
        "deeply nested array": "x = " + "[" * 100_000 + "]" * 100_000 + "\n",
        "deeply nested tables": "".join(f"[{'.'.join(['a'] * k)}]\n" for k in range(1, 300)),
        "5000-digit integer": "x = " + "9" * 5000 + "\n",
        "empty": "",
        "binary": bytes(range(256)) * 50,
    }
    if big:
        generic["huge file (60 MB comment)"] = "#" + "x" * 60_000_000 + "\n"

    def sub(text: str, old: str, new: str) -> str:
        assert old in text, old
        return text.replace(old, new, 1)

    p_edits = {  # key: the whole line that replaces its line
        "peak torque 1e300": ("peak_torque_nm", "peak_torque_nm = 1e300"),
        "wheel radius 1e-200": ("wheel_radius_m", "wheel_radius_m = 1e-200"),
        "mass 0": ("mass_kg", "mass_kg = 0.0"),
        "mass negative": ("mass_kg", "mass_kg = -2100.0"),
        "mass nan": ("mass_kg", "mass_kg = nan"),
        "mass inf": ("mass_kg", "mass_kg = inf"),
        "mass a string": ("mass_kg", "mass_kg = 'heavy'"),
        "mass a table": ("mass_kg", "mass_kg = {a = 1}"),
        "mass a bool": ("mass_kg", "mass_kg = true"),
        "mass 10^400 (int too big for a float)": ("mass_kg", "mass_kg = 1" + "0" * 400),
        "unknown key (typo)": ("mass_kg", "mass_kg = 2100.0\nmas_kg = 2100.0"),
        "capacity 0": ("capacity_ah", "capacity_ah = 0.0"),
    }
    cases = []
    for i, (n, t) in enumerate(generic.items()):
        cases.append(Case("params TOML", n, SIM + ["--params", _w(d, f"params_g{i}.toml", t)]))
        cases.append(Case("ECU calibration TOML", n, SIM + ["--strategy", "BM13", "--ecu-calibration",
                                                             _w(d, f"ecu_g{i}.toml", t)]))
        cases.append(Case("scenario TOML", n, RUN + ["--scenario", _w(d, f"scen_g{i}.toml", t)]))
        cases.append(Case("course TOML", n, ["simulate", "--course-file", _w(d, f"course_g{i}.toml", t),
                                             "--no-reference", "--duration", "1"]))
    for i, (n, (key, rep)) in enumerate(p_edits.items()):
        key_line = next(line for line in params.splitlines() if line.startswith(key + " "))
        text = sub(params, key_line, rep)
        cases.append(Case("params TOML", n, SIM + ["--params", _w(d, f"params_{i}.toml", text)]))
    e_edits = {
        "unknown key in supervision.plausible": ("[supervision.plausible]\n", "[supervision.plausible]\nspeed_rmp = 1\n"),
        "unknown key in supervision.substitutes": ("[supervision.substitutes]\n", "[supervision.substitutes]\nbogus = 1\n"),
        "unknown key in [supervision]": ("[supervision]\n", "[supervision]\nsafe_stop_ramp = 1\n"),
        "alpha negative": ("[designs.BM13]\n", "[designs.BM13]\nalpha_nm = -40.0\n"),
        "dt_s inf": ("[designs.BM6]\nkind = \"time\"\ndt_s = 30.0", "[designs.BM6]\nkind = \"time\"\ndt_s = inf"),
        "unknown design kind": ("[designs.BM1]\nkind = \"optimal\"", "[designs.BM1]\nkind = \"magic\""),
        "active strategy missing": ("active = \"BM13\"", "active = \"BM99\""),
        "u_f 7": ("[designs.BM5]\nkind = \"constant\"\nu_f = 0.5", "[designs.BM5]\nkind = \"constant\"\nu_f = 7.0"),
        "u_f nan": ("[designs.BM5]\nkind = \"constant\"\nu_f = 0.5", "[designs.BM5]\nkind = \"constant\"\nu_f = nan"),
    }
    for i, (n, (old, new)) in enumerate(e_edits.items()):
        if old not in ecu:
            continue
        cases.append(Case("ECU calibration TOML", n, SIM + ["--strategy", "BM13", "--ecu-calibration",
                                                            _w(d, f"ecu_{i}.toml", ecu.replace(old, new, 1))]))
    s_entries = {
        "rate inf": 'kind = "noise"\nstart_s = 0.5\nend_s = 0.8\nrate = inf\n',
        "rate nan": 'kind = "noise"\nstart_s = 0.5\nend_s = 0.8\nrate = nan\n',
        "rate 1e9": 'kind = "noise"\nstart_s = 0.5\nend_s = 0.8\nrate = 1e9\n',
        "start nan": 'kind = "drop"\ntarget = "VEH_Pedals"\nstart_s = nan\n',
        "unknown kind": 'kind = "explode"\ntarget = "VEH_Pedals"\n',
        "missing target": 'kind = "drop"\nstart_s = 0.5\n',
        "delta inf": 'kind = "jump"\ntarget = "front_stator_c"\nstart_s = 0.5\ndelta = inf\n',
        "fail inf": 'kind = "txfull"\nstart_s = 0.5\nend_s = 0.6\nfail = inf\n',
        "target a number": 'kind = "drop"\ntarget = 5\nstart_s = 0.5\n',
    }
    for i, (n, e) in enumerate(s_entries.items()):
        cases.append(Case("scenario TOML", n, RUN + ["--scenario", _w(d, f"scen_{i}.toml", "[[fault]]\n" + e)]))
    c_edits = {
        "radius 0": ("radius_m = 80", "radius_m = 0"),
        "angle 1e9": ("angle_deg = 70", "angle_deg = 1e9"),
        "length 1e12": ("length_m = 119", "length_m = 1e12"),
        "grade 1e6": ("grade_pct = 1.0", "grade_pct = 1e6"),
        "lateral accel nan": ("lateral_accel_ms2 = 4.0", "lateral_accel_ms2 = nan"),
        "turn sideways": ('turn = "left"', 'turn = "up"'),
        "100 000 segments": ("[[segment]]\nlength_m = 119\ngrade_pct = 0.0\n",
                             "[[segment]]\nlength_m = 1\ngrade_pct = 0.0\n" * 100_000),
    }
    for i, (n, (old, new)) in enumerate(c_edits.items()):
        cases.append(Case("course TOML", n, ["simulate", "--course-file", _w(d, f"course_{i}.toml", course.replace(old, new, 1)),
                                             "--no-reference", "--duration", "1"]))
    return cases


# -- DBC --------------------------------------------------------------------------------
def dbc_cases(d: Path, big: bool = True) -> list[Case]:
    dbc = _shipped("dbc/opener.dbc")
    lines = dbc.splitlines(keepends=True)
    pedal_sig = next(i for i, line in enumerate(lines) if line.strip().startswith("SG_ accel_pedal_pct"))
    edits = {}
    big = list(lines)
    big[pedal_sig] = big[pedal_sig].replace("@1+", "@0+", 1)
    edits["big-endian signal"] = "".join(big)
    no_pedals = []
    skip = False
    for line in lines:
        if line.startswith("BO_ 256 "):
            skip = True
            continue
        if skip and line.startswith(" SG_"):
            continue
        skip = False
        no_pedals.append(line)
    edits["missing VEH_Pedals"] = "".join(no_pedals)
    zero = list(lines)
    zero[pedal_sig] = zero[pedal_sig].replace("(0.025,0)", "(0,0)", 1)
    edits["scale 0"] = "".join(zero)
    edits["64-byte message"] = dbc.replace("BO_ 256 VEH_Pedals: 8 VEHICLE", "BO_ 256 VEH_Pedals: 64 VEHICLE", 1)
    edits["no E2E data ids"] = "".join(line for line in lines if "E2EDataId" not in line)
    edits["no SecOC data ids"] = "".join(line for line in lines if "SecOCDataId" not in line)
    edits["two messages, one SecOC data id"] = dbc.replace('BA_ "SecOCDataId" BO_ 256 8448;', 'BA_ "SecOCDataId" BO_ 256 8704;', 1)
    edits["duplicate frame id"] = dbc.replace("BO_ 272 VEH_Dynamics", "BO_ 256 VEH_Dynamics", 1)
    edits["garbage"] = "BO_ x y z\nSG_ ???\n" * 10
    edits["empty"] = ""
    if big:
        edits["huge (40 MB comment)"] = dbc + 'CM_ "' + "x" * 40_000_000 + '";\n'
    edits["signal beyond the frame"] = dbc.replace("BO_ 256 VEH_Pedals: 8 VEHICLE", "BO_ 256 VEH_Pedals: 2 VEHICLE", 1)
    cases = []
    for i, (n, t) in enumerate(edits.items()):
        f = _w(d, f"dbc_{i}.dbc", t)
        cases.append(Case("DBC", n, RUN + ["--dbc", f]))
        # analyze needs only its four signals' messages: a DBC without the pedals may serve it
        either = n in ("missing VEH_Pedals", "no E2E data ids", "64-byte message", "big-endian signal",
                       "no SecOC data ids", "two messages, one SecOC data id")
        cases.append(Case("DBC (analyze)", n, ["analyze", "--dbc", f, str(ROOT / "tests" / "golden" / "nedc_30s_bm13_lockstep.mcap"),
                                               "--out", str(d / f"an_dbc_{i}"), "--no-plots"],
                          expect="either" if either else "refused"))
    return cases


# -- .npz -------------------------------------------------------------------------------
def _npy_header(shape: tuple, dtype: str = "<f8") -> bytes:
    hdr = repr({"descr": dtype, "fortran_order": False, "shape": shape}).encode()
    hdr += b" " * (63 - (len(hdr) + 10) % 64) + b"\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(hdr)) + hdr


def npz_cases(d: Path, big: bool = True) -> list[Case]:
    import numpy as np

    files = {}
    files["not a zip"] = b"PK\x03\x04 this is not really a zip"
    p = d / "npz_shape.npz"
    with zipfile.ZipFile(p, "w") as z:
        z.writestr("meta.npy", _npy_header(()) + b"\0" * 8)
        z.writestr("trac_uf.npy", _npy_header((10 ** 6, 10 ** 6)) + b"\0" * 64)
    files["1e12-element shape"] = p.read_bytes()
    p = d / "npz_bomb.npz"
    with zipfile.ZipFile(p, "w", compression=zipfile.ZIP_DEFLATED) as z, \
            z.open("trac_uf.npy", "w", force_zip64=True) as m:
        m.write(_npy_header((256 << 20,)))
        block = b"\0" * (16 << 20)
        for _ in range(128 if big else 4):  # 2 GiB of zeros, a few MB deflated (64 MiB: twice the member cap)
            m.write(block)
    files["zip bomb (2 GiB of zeros)" if big else "zip bomb (64 MiB of zeros)"] = p.read_bytes()
    p = d / "npz_obj.npz"
    np.savez(p, meta=np.array([{"a": 1}], dtype=object))
    files["pickled object array"] = p.read_bytes()
    p = d / "npz_empty.npz"
    np.savez(p)
    files["no arrays"] = p.read_bytes()
    shipped = dict(np.load(ROOT / "firmware_py/cal/motor_map.npz", allow_pickle=False))
    bad = dict(shipped)
    k = next(k for k in bad if bad[k].ndim >= 2)
    bad[k] = np.full_like(bad[k], np.nan, dtype=float)
    p = d / "npz_nan.npz"
    np.savez(p, **bad)
    files["NaN split table"] = p.read_bytes()
    bad = dict(shipped)
    bad[k] = bad[k].astype("<U3")
    p = d / "npz_str.npz"
    np.savez(p, **bad)
    files["strings for numbers"] = p.read_bytes()
    cases = []
    for i, (n, b) in enumerate(files.items()):
        f = _w(d, f"npz_{i}.npz", b)
        cases.append(Case("motor map .npz", n, SIM + ["--strategy", "BM1", "--motor-map", f]))
        cases.append(Case("predictor .npz", n, SIM + ["--strategy", "PRED4", "--predictor", f]))
    return cases


# -- MCAP logs ----------------------------------------------------------------------------
def _log_with(d: Path, name: str, raw_payloads: list[bytes], metadata: dict | None = None) -> str:
    from mcap.writer import CompressionType, Writer

    p = d / name
    with open(p, "wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD)
        w.start(profile="", library="crafted")
        s = w.register_schema("can_msgs/Frame", "jsonschema", b"{}")
        c = w.register_channel("/can/raw", "json", s, {})
        if metadata:
            w.add_metadata("opener", metadata)
        for i, data in enumerate(raw_payloads):
            w.add_message(c, log_time=i * 10_000_000, publish_time=i * 10_000_000, sequence=i, data=data)
        w.finish()
    return str(p)


def _frame(fid: int, data: bytes, t_ns: int = 0) -> bytes:
    import json

    return json.dumps({"header": {"stamp": {"sec": t_ns // 10 ** 9, "nsec": t_ns % 10 ** 9}, "frame_id": "can0"},
                       "id": fid, "is_rtr": False, "is_extended": False, "is_error": False, "is_fd": False,
                       "dlc": len(data), "data": base64.b64encode(data).decode()}).encode()


def _tick(t_ns: int, frames: list[tuple[int, bytes]] | None = None, raw_frames: list | None = None) -> bytes:
    """A /can/raw message of format 2 (one message a tick), as McapLog writes it."""
    import json

    fs = raw_frames if raw_frames is not None else [{"t": t_ns + i, "id": fid, "data": base64.b64encode(data).decode()}
                                                     for i, (fid, data) in enumerate(frames or [])]
    return json.dumps({"header": {"stamp": {"sec": t_ns // 10 ** 9, "nsec": t_ns % 10 ** 9}, "frame_id": "can0"},
                       "tick_time": True, "frames": fs}, separators=(",", ":")).encode()


EXPORTABLE = ("SIM_Sync tick 2^32-2", "course name ../../escape", "ticks: frames out of tick order",
              "ticks: a flood without syncs")  # MCAP cases with valid frames


def mcap_cases(d: Path, big: bool = True) -> list[Case]:
    sys.path.insert(0, str(ROOT))
    from dbc.codec import default_codec
    from dbc.lockstep import sync_data

    codec = default_codec()
    golden = (ROOT / "tests" / "golden" / "nedc_30s_bm13_lockstep.mcap").read_bytes()
    files = {
        "not an MCAP": _w(d, "log_text.mcap", "hello"),
        "empty": _w(d, "log_empty.mcap", b""),
        "magic only": _w(d, "log_magic.mcap", b"\x89MCAP0\r\n"),
        "truncated at 1 kB": _w(d, "log_trunc.mcap", golden[:1024]),
        "raw not JSON": _log_with(d, "log_nojson.mcap", [b"\xff\xfe not json"] * 5),
        "raw without id": _log_with(d, "log_noid.mcap", [b'{"data": "AAAA"}'] * 5),
        "raw id a list": _log_with(d, "log_idlist.mcap", [b'{"id": [1, 2], "data": "AAAA"}'] * 5),
        "raw data not base64": _log_with(d, "log_b64.mcap", [b'{"id": 16, "data": "!!!"}'] * 5),
        "raw data 1 MB": _log_with(d, "log_bigdata.mcap", [_frame(0x10, b"\0" * 1_000_000)] * 3),
        "SIM_Sync tick 2^32-2": _log_with(d, "log_tick.mcap", [_frame(0x10, sync_data(codec, 0)),
                                                               _frame(0x10, sync_data(codec, 2 ** 32 - 2))]),
        "course name ../../escape": _log_with(d, "log_path.mcap", [_frame(0x10, sync_data(codec, 0))],
                                              {"course": "../../escaped", "strategy": "../../escaped2"}),
    }
    # format 2 (a tick's frames a message): counts and orders that lie
    sync = codec["SIM_Sync"].frame_id
    files["ticks: a million frames"] = _log_with(d, "log_tick_million.mcap", [
        _tick(0, raw_frames=[{}] * 1_000_000), _tick(0, raw_frames=[{"id": 16, "t": 0, "data": ""}] * 5_000)])
    files["ticks: frames out of tick order"] = _log_with(d, "log_tick_order.mcap", [
        _tick(10_000_000 * (5 - k), [(sync, sync_data(codec, 5 - k)), (0x100, bytes(8))]) for k in range(5)])
    files["ticks: a flood without syncs"] = _log_with(d, "log_tick_flood.mcap", [
        _tick(0, [(0x5A5, bytes([i & 0xFF] * 8)) for i in range(1024)]) for _ in range(200)])
    files["ticks: frames not a list"] = _log_with(d, "log_tick_notlist.mcap", [
        b'{"tick_time":true,"frames":{"id":16}}', b'{"tick_time":"yes","frames":[]}',
        b'{"frames":[1,"x",null,{"id":16,"t":-1,"data":"AA=="}]}'])
    # a chunk that says it inflates to 1 TiB
    lie = bytearray(golden)
    i = lie.find(b"\x06", 8)  # the first record after the header is the header (0x01); find the first chunk
    off = 8
    while off < len(lie):
        op, ln = lie[off], struct.unpack_from("<Q", lie, off + 1)[0]
        if op == 0x06:
            struct.pack_into("<Q", lie, off + 9 + 16, 1 << 40)
            break
        off += 9 + ln
    files["chunk declaring 1 TiB"] = _w(d, "log_lie.mcap", bytes(lie))
    del i
    # a zstd bomb: a chunk of ~ 2 GB of zeros compressed to a few kB
    try:
        import zstandard

        cobj = zstandard.ZstdCompressor(level=3).compressobj()
        block = b"\0" * (16 << 20)
        bomb = b"".join(cobj.compress(block) for _ in range(64)) + cobj.flush()
        body = struct.pack("<QQQI", 0, 0, 1 << 30, 0) + struct.pack("<I", 4) + b"zstd" + struct.pack("<Q", len(bomb)) + bomb
        files["zstd bomb (1 GiB)"] = _w(d, "log_bomb.mcap", b"\x89MCAP0\r\n" + golden[8:8 + 9 + struct.unpack_from("<Q", golden, 9)[0]]
                                        + b"\x06" + struct.pack("<Q", len(body)) + body)
    except ImportError:
        pass
    cases = []
    for n, f in files.items():
        cases.append(Case("MCAP log (replay)", n, ["replay", f]))
        out = d / f"an_{Path(f).stem}"
        cases.append(Case("MCAP log (analyze)", n, ["analyze", f, "--out", str(out), "--no-plots"],
                          must_not_exist=[d / "escaped", d / "escaped2", ROOT / "escaped", ROOT / "escaped2"]))
        # export writes whatever frames the log has (these two hold valid ones) and nothing
        # for a log it refuses
        exported = d / f"ex_{Path(f).stem}.asc"
        cases.append(Case("MCAP log (export)", n, ["export", f, str(exported)],
                          expect="ok" if n in EXPORTABLE else "refused",
                          must_not_exist=[] if n in EXPORTABLE else [exported]))
    return cases


# -- fault specs and numeric options ------------------------------------------------------
# -- SecOC key files --------------------------------------------------------------------
def key_cases(d: Path, big: bool = True) -> list[Case]:
    key = "00112233445566778899aabbccddeeff"
    texts = {
        "empty": "", "garbage": "\x00\xff not toml at all", "no [keys]": "development = false\n",
        "a key of 15 bytes": f'[keys]\nEM = "{key[:-2]}"\n', "a key not hex": f'[keys]\nEM = "{key[:-1]}g"\n',
        "a key as a number": "[keys]\nEM = 7\n", "unknown key": f'[keys]\nEM = "{key}"\nextra = 1\n',
        "development as a string": f'development = "yes"\n[keys]\nEM = "{key}"\n',
        "a node missing": f'[keys]\nEM = "{key}"\nSIM = "{key}"\n',
        "1000 keys": "[keys]\n" + "".join(f'K{i} = "{key}"\n' for i in range(1000)),
        "10 MB": "# " + "x" * (10 << 20),
    }
    cases = [Case("key file", n, RUN + ["--keys", _w(d, f"keys_{i}.toml", t)]) for i, (n, t) in enumerate(texts.items())]
    cases.append(Case("key file", "missing", RUN + ["--keys", str(d / "no_such_keys.toml")]))
    cases.append(Case("key file", "a directory", RUN + ["--keys", str(d)]))
    if big:
        cases.append(Case("key file", "/dev/zero", RUN + ["--keys", "/dev/zero"]))
    cases.append(Case("key file", "ecu: a key of 15 bytes", ["ecu", "-i", "virtual", "-c", "crafted", "--keys",
                                                             _w(d, "keys_ecu.toml", texts["a key of 15 bytes"])]))
    cases.append(Case("key file", "replay: garbage", ["replay", str(ROOT / "tests/golden/nedc_30s_bm13_lockstep.mcap"),
                                                      "--keys", _w(d, "keys_replay.toml", texts["garbage"])]))
    return cases


def spec_cases(d: Path, big: bool = True) -> list[Case]:
    specs = ["noise@1-2,rate=inf", "noise@1-2,rate=nan", "noise@1-2,rate=1e9", "txfull@1-2,fail=inf",
             "jump:front_stator_c@1,delta=inf", "drop:VEH_Pedals@nan-2", "drop:VEH_Pedals@5-1", "drop:NOPE@1-2",
             "kill:ecu@-1", "", "drop:VEH_Pedals@1-2,ms=1e300", "delay:VEH_Pedals@1-2,ms=-5", "explode:x@1",
             "freeze:no_such_signal@1", "drop:VEH_Pedals@1e308-inf"]
    cases = [Case("fault spec", repr(s), RUN + ["--fault", s]) for s in specs]
    numeric = {
        "--ambient nan": SIM + ["--ambient", "nan"],
        "--duration nan": ["simulate", "--cycle", "nedc", "--duration", "nan", "--no-reference"],
        "--duration -1": ["simulate", "--cycle", "nedc", "--duration", "-1", "--no-reference"],
        "--duration inf": ["simulate", "--cycle", "nedc", "--duration", "inf", "--no-reference"],
        "--soc nan": SIM + ["--soc", "nan"],
        "--soc 2": SIM + ["--soc", "2"],
        "--hold-temperatures 1e9": SIM + ["--hold-temperatures", "1e9"],
        "--hold-temperatures nan": SIM + ["--hold-temperatures", "nan"],
        "replay --speed 0": ["replay", str(ROOT / "tests/golden/nedc_30s_bm13_lockstep.mcap"), "--realtime",
                             "--speed", "0", "-i", "virtual", "-c", "crafted"],
        "replay --speed nan": ["replay", str(ROOT / "tests/golden/nedc_30s_bm13_lockstep.mcap"), "--realtime",
                               "--speed", "nan", "-i", "virtual", "-c", "crafted"],
        "run --ack-timeout 0": RUN + ["--ack-timeout", "0"],
        "run --ack-timeout nan": RUN + ["--ack-timeout", "nan"],
        "study --jobs 0": ["study", "--jobs", "0", "--duration", "1", "--cycles", "nedc", "--strategies", "BM1",
                           "--out", str(d / "st0")],
        "study --alpha 0:1e9:1e-9": ["study", "--alpha", "0:1e9:1e-9", "--beta", "0:10:5", "--duration", "1",
                                     "--cycles", "nedc", "--out", str(d / "st1")],
        "study sync-sensitivity --to-torque 0.05": ["study", "--preset", "sync-sensitivity", "--to-torque", "0.05",
                                                    "--duration", "1", "--out", str(d / "st2")],
        "study sync-sensitivity --sync-power 1e12": ["study", "--preset", "sync-sensitivity", "--sync-power", "1e12",
                                                     "--duration", "1", "--out", str(d / "st3")],
        "study sync-sensitivity --to-torque 1e9": ["study", "--preset", "sync-sensitivity", "--to-torque", "1e9",
                                                   "--duration", "1", "--out", str(d / "st4")],
        "track --runs 0": ["track", "--course", "1", "--strategy", "BM5", "--runs", "0", "--embedded",
                           "--log-dir", str(d / "tr")],
        "track --runs 1e9": ["track", "--course", "1", "--strategy", "BM5", "--runs", "1000000000", "--embedded",
                             "--log-dir", str(d / "tr")],
        "analyze --step 0": ["analyze", str(ROOT / "tests/golden/nedc_30s_bm13_lockstep.mcap"), "--step", "0",
                             "--out", str(d / "an0"), "--no-plots"],
        "analyze --step nan": ["analyze", str(ROOT / "tests/golden/nedc_30s_bm13_lockstep.mcap"), "--step", "nan",
                               "--out", str(d / "an1"), "--no-plots"],
        "analyze --sigma-floor nan": ["analyze", str(ROOT / "tests/golden/nedc_30s_bm13_lockstep.mcap"),
                                      "--sigma-floor", "nan", "--out", str(d / "an2"), "--no-plots"],
        "optimize --u0 nan": ["optimize", "--cycle", "nedc", "--to", "20", "--u0", "nan", "--no-figures",
                              "--out", str(d / "op0")],
        "optimize --from nan": ["optimize", "--cycle", "nedc", "--from", "nan", "--to", "20", "--no-figures",
                                "--out", str(d / "op1")],
        "optimize --to 1e12": ["optimize", "--cycle", "nedc", "--to", "1e12", "--no-figures", "--out", str(d / "op2")],
        "train-predictor --hidden 0": ["train-predictor", "--hidden", "0", "--duration", "5", "--out", str(d / "tp")],
        "train-predictor --horizons nan": ["train-predictor", "--horizons", "nan", "--duration", "5",
                                           "--out", str(d / "tp2")],
        "ecu --duration nan": ["ecu", "-i", "virtual", "-c", "crafted", "--duration", "nan"],
        "sim --ambient inf": ["sim", "--cycle", "nedc", "-i", "virtual", "-c", "crafted", "--ambient", "inf"],
    }
    cases += [Case("numeric option", n, a) for n, a in numeric.items()]
    return cases


# -- running ------------------------------------------------------------------------------
def _limit() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (MEM_CAP, MEM_CAP))


def run_case(case: Case, cwd: Path) -> Outcome:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    t0 = time.monotonic()
    try:
        p = subprocess.run([sys.executable, "-m", "vehicle_sim.commands", *case.argv], capture_output=True, text=True,
                           timeout=TIME_CAP, cwd=cwd, env=env, preexec_fn=_limit, errors="replace")
    except subprocess.TimeoutExpired:
        return Outcome(case, False, f"no answer within {TIME_CAP:g} s", TIME_CAP)
    dt = time.monotonic() - t0
    err = [line for line in p.stderr.splitlines() if line.strip()]
    escaped = [str(x) for x in case.must_not_exist if x.exists()]
    if escaped:
        return Outcome(case, False, f"wrote outside its folder: {', '.join(escaped)}", dt)
    if "Traceback" in p.stderr:
        return Outcome(case, False, "traceback: " + (err[-1] if err else ""), dt)
    if p.returncode < 0:
        return Outcome(case, False, f"killed by signal {-p.returncode}", dt)
    if case.expect == "ok" or (case.expect == "either" and p.returncode == 0):
        return Outcome(case, p.returncode == 0, f"exit {p.returncode}" + (f": {err[-1]}" if err else ""), dt)
    if p.returncode != 2:
        return Outcome(case, False, f"exit {p.returncode} (want 2)" + (f": {err[-1][:150]}" if err else ""), dt)
    if len(err) != 1:
        return Outcome(case, False, f"{len(err)} lines on stderr: " + " | ".join(e[:80] for e in err[:3]), dt)
    return Outcome(case, True, err[0][:160], dt)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--only", metavar="CLASS", help="only the classes whose name contains this")
    ap.add_argument("--list", action="store_true", help="list the cases, run nothing")
    ap.add_argument("--verbose", action="store_true", help="print every case, not only the failures")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="crafted-") as tmp:
        d = Path(tmp)
        (d / "cwd").mkdir()
        cases = []
        for make in (cycle_cases, toml_cases, dbc_cases, npz_cases, mcap_cases, key_cases, spec_cases):
            cases += make(d)
        if args.only:
            cases = [c for c in cases if args.only.lower() in c.cls.lower()]
        if args.list:
            for c in cases:
                print(f"{c.cls:22s} {c.name}")
            print(f"{len(cases)} cases")
            return 0
        t0 = time.monotonic()
        with ThreadPoolExecutor(args.jobs) as ex:
            outcomes = list(ex.map(lambda c: run_case(c, d / "cwd"), cases))
        by_cls: dict[str, list[Outcome]] = {}
        for o in outcomes:
            by_cls.setdefault(o.case.cls, []).append(o)
            if args.verbose or not o.ok:
                print(f"{'ok  ' if o.ok else 'FAIL'} {o.case.cls:22s} {o.case.name[:40]:40s} {o.seconds:5.1f} s  {o.why}")
        print()
        print(f"{'class':24s} {'cases':>5s} {'clean':>5s}")
        for cls, os_ in by_cls.items():
            print(f"{cls:24s} {len(os_):5d} {sum(o.ok for o in os_):5d}")
        good = sum(o.ok for o in outcomes)
        print(f"\n{good} of {len(outcomes)} crafted inputs handled cleanly "
              f"({time.monotonic() - t0:.0f} s, memory cap {MEM_CAP >> 20} MiB, time cap {TIME_CAP:g} s each)")
        return 0 if good == len(outcomes) else 1


if __name__ == "__main__":
    sys.exit(main())
