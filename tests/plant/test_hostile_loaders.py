"""Hostile input files for the loaders: plant parameters, ECU calibration, the .npz tables
(motor map, predictor), courses, cycles and the reading of fault scenarios.

Each concrete attack a tester found has an example here; each loader also gets
structure-aware hypothesis properties (valid TOML / CSV / .npz carrying hostile
values, unknown keys, byte-mutated shipped files): the loader returns a valid
object or raises its own OpenerError subclass with one line, nothing else. The
memory and time property runs ``opener simulate`` on the bombs in children with
an address-space cap (RLIMIT_AS, 1 GiB) and a time cap: one line, exit 2, no kill.
"""

from __future__ import annotations

import json
import math
import os
import re
import struct
import subprocess
import sys
import time
import tomllib
import zipfile
from dataclasses import fields, is_dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numpy.lib import format as npy

import vehicle_sim
from dbc.bus.faults import FaultError, load_scenario
from dbc.common import tomlfile
from dbc.common.errors import OpenerError
from firmware_py.core import calfile
from firmware_py.core.calibration import DEFAULT_ECU, SIGNALS, CalibrationError, EcuCalibration, load_ecu
from firmware_py.core.motor_map import DEFAULT_MAP, MotorMap, load_motor_map
from firmware_py.core.predictor import DEFAULT_PATH as DEFAULT_PREDICTOR
from firmware_py.core.predictor import PredictorSet, load_predictors
from vehicle_sim.driving import cycles
from vehicle_sim.driving.courses import DATA_DIR as COURSE_DIR
from vehicle_sim.driving.courses import Course, CourseError, load_course_file
from vehicle_sim.driving.cycles import Cycle, CycleError, load_cycle_file
from vehicle_sim.plant.parameters import DEFAULT_PARAMS, RANGES, ParameterError, PlantParams, load_params

WORKTREE = Path(vehicle_sim.__file__).resolve().parents[1]
PARAMS_TEXT = DEFAULT_PARAMS.read_text()
ECU_TEXT = DEFAULT_ECU.read_text()
COURSE_TEXT = (COURSE_DIR / "course1.toml").read_text()
SCENARIO_TEXT = '[[fault]]\nkind = "drop"\ntarget = "VEH_Pedals"\nstart_s = 1.0\nend_s = 2.0\n'
MAP_BYTES = DEFAULT_MAP.read_bytes()
CYCLE_TEXT = (cycles.DATA_DIR / "us06.csv").read_text()

HYP = settings(max_examples=25, deadline=None, derandomize=True, database=None,
               suppress_health_check=list(HealthCheck))

TOML_LOADERS = {
    "params": (load_params, ParameterError),
    "ecu": (load_ecu, CalibrationError),
    "course": (load_course_file, CourseError),
    "scenario": (load_scenario, FaultError),
}


def refused(load, path, error=OpenerError, says: str = "") -> str:
    """``load(path)`` raises ``error`` with one short line naming the file (and ``says``)."""
    with pytest.raises(error) as exc:
        load(path)
    msg = str(exc.value)
    assert "\n" not in msg and str(path) in msg and says in msg, msg
    assert len(msg) < 1200, msg   # the longest: an unknown key with the 27 allowed signal names
    return msg


def loads_or_refuses(load, path, error, check=None) -> None:
    """The property every loader keeps: a valid object, or its own error in one line."""
    try:
        obj = load(path)
    except error as exc:
        msg = str(exc)
        assert "\n" not in msg and str(path) in msg and len(msg) < 1200, msg
        return
    if check is not None:
        check(obj)


# -- hostile values, written as TOML --------------------------------------------------
def _toml_float(x: float) -> str:
    if math.isnan(x):
        return "nan"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return repr(x)


TOML_LITERAL = st.one_of(
    st.floats().map(_toml_float),
    st.integers(min_value=-(10 ** 400), max_value=10 ** 400).map(str),
    st.sampled_from(["true", "false", '"text"', "{a = 1}", "[]", "[1, 2, 3]", "1979-05-27T07:32:00Z", "0", "-1",
                     "1e-300", "1e300", "-1e-300", "nan", "-inf", '""', "[[1]]", "[nan]", "[1e300, 2e300]",
                     "9" * 400, "0.0", "1", "2", "100", "[0.0, 1.0]", '["VEH_Pedals"]', '"left"']),
    st.lists(st.floats().map(_toml_float), max_size=5).map(lambda xs: "[" + ", ".join(xs) + "]"),
    st.text(max_size=20).map(json.dumps),
)


def toml_targets(text: str) -> list[tuple[str, int, str]]:
    """(section, occurrence, key) of every value in a TOML text of simple tables."""
    out, seen = [], {}
    section, occ = "", 0
    for line in text.splitlines():
        m = re.match(r"\s*\[\[?\s*([^\]]+?)\s*\]\]?\s*(#.*)?$", line)
        if m:
            section = m.group(1)
            occ = seen[section] = seen.get(section, -1) + 1
            continue
        m = re.match(r"\s*([A-Za-z0-9_]+)\s*=", line)
        if m:
            out.append((section, occ, m.group(1)))
    return out


def replace_value(text: str, section: str, occ: int, key: str, literal: str) -> str:
    lines = text.splitlines()
    cur, seen = "", {}
    for i, line in enumerate(lines):
        m = re.match(r"\s*\[\[?\s*([^\]]+?)\s*\]\]?\s*(#.*)?$", line)
        if m:
            cur = m.group(1)
            seen[cur] = seen.get(cur, -1) + 1
            continue
        if cur == section and seen.get(cur, 0) == occ and re.match(rf"\s*{re.escape(key)}\s*=", line):
            lines[i] = f"{key} = {literal}"
            return "\n".join(lines) + "\n"
    raise AssertionError((section, occ, key))


def insert_key(text: str, section: str, occ: int, line_: str) -> str:
    """``line_`` as the first entry of the ``occ``-th table ``section`` ('' = the root)."""
    lines = text.splitlines()
    if section == "":
        return line_ + "\n" + text
    seen = {}
    for i, line in enumerate(lines):
        m = re.match(r"\s*\[\[?\s*([^\]]+?)\s*\]\]?\s*(#.*)?$", line)
        if m:
            seen[m.group(1)] = seen.get(m.group(1), -1) + 1
            if m.group(1) == section and seen[section] == occ:
                lines.insert(i + 1, line_)
                return "\n".join(lines) + "\n"
    raise AssertionError(section)


def mutate_bytes(data: bytes, edits: list[tuple[int, int, int]]) -> bytes:
    """Apply (position, kind, byte) edits: 0 replace, 1 insert, 2 delete."""
    b = bytearray(data)
    for pos, kind, val in edits:
        if not b:
            break
        p = pos % len(b)
        if kind == 0:
            b[p] = val
        elif kind == 1:
            b.insert(p, val)
        else:
            del b[p]
    return bytes(b)


EDITS = st.lists(st.tuples(st.integers(0, 1 << 30), st.integers(0, 2), st.integers(0, 255)), min_size=1, max_size=6)


# == the shared TOML reader: every loader, every structural attack ======================
STRUCTURAL = {
    "deep arrays": ("a = " + "[" * 5000 + "]" * 5000, "nested too deeply"),
    "deep inline tables": ("a = " + "{b = " * 3000 + "1" + "}" * 3000, "nested"),  # tomllib may parse it: then the depth check
    "deep dotted key": ("a." * 12 + "b = 1", "nested more than 8"),
    "quadratic dotted key": ("a." * 40000 + "b = 1", "dotted key"),     # tomllib: ~90 s before
    "5000-digit integer": ("a = " + "9" * 5000, "more than 4300 digits"),
    "integer beyond a float": ("a = " + "9" * 400, "beyond the range of a number"),
    "larger than the cap": ("# " + "x" * (300 << 10), "larger than"),
    "bad UTF-8": (b"a = 1 # \xff\xfe\n", "not"),
    "a NUL byte": ("a = 1\x00\n", "not"),
}


@pytest.mark.parametrize("loader", TOML_LOADERS)
@pytest.mark.parametrize("attack", STRUCTURAL)
def test_every_toml_loader_refuses_structural_attacks_in_one_line(tmp_path, loader, attack):
    load, error = TOML_LOADERS[loader]
    text, says = STRUCTURAL[attack]
    f = tmp_path / "x.toml"
    f.write_bytes(text if isinstance(text, bytes) else text.encode())
    t0 = time.process_time()
    refused(load, f, error, says)
    assert time.process_time() - t0 < 5.0


@pytest.mark.parametrize("loader", TOML_LOADERS)
def test_every_toml_loader_reads_through_its_cap_and_refuses_what_is_no_file(tmp_path, loader):
    load, error = TOML_LOADERS[loader]
    if os.path.exists("/dev/zero"):   # endless: only MAX_TOML_BYTES + 1 bytes are ever read
        refused(load, Path("/dev/zero"), error, "larger than")
    refused(load, tmp_path, error, "cannot read")
    refused(load, tmp_path / "none.toml", error, "cannot read")


def test_the_shipped_toml_files_pass_the_reader_with_room():
    for p in (DEFAULT_PARAMS, DEFAULT_ECU, COURSE_DIR / "course1.toml", COURSE_DIR / "course2.toml"):
        raw = p.read_bytes()
        assert len(raw) * 30 < tomlfile.MAX_TOML_BYTES
        assert tomlfile.longest_dotted_run(raw.decode()) <= 4
        tomlfile.parse_toml(raw, str(p), OpenerError)


def test_check_tree_walks_any_depth_without_recursion():
    deep: list = []
    node = deep
    for _ in range(100_000):
        node.append([])
        node = node[0]
    with pytest.raises(OpenerError, match="nested more than 8"):
        tomlfile.check_tree({"a": deep}, "x", OpenerError)
    with pytest.raises(OpenerError, match="beyond the range"):
        tomlfile.check_tree({"a": [1, 2, {"b": -(10 ** 309)}]}, "x", OpenerError)
    tomlfile.check_tree({"a": [1, 2, {"b": 10 ** 300, "c": True}]}, "x", OpenerError)


# == plant parameters ====================================================================
def _write(tmp_path, text, name="x.toml"):
    f = tmp_path / name
    f.write_text(text)
    return f


@pytest.mark.parametrize("key, value, says", [
    ("peak_torque_nm", "1e300", "pmsm.peak_torque_nm: 1e+300 is outside the sensible range [20, 2500]"),
    ("wheel_radius_m", "1e-200", "vehicle.wheel_radius_m: 1e-200 is outside the sensible range"),
    ("mass_kg", "1e-300", "vehicle.mass_kg: 1e-300 is outside the sensible range"),
    ("mass_kg", "0.0", "vehicle.mass_kg: must be > 0"),
    ("capacity_ah", "-131.0", "battery.capacity_ah: must be > 0"),
    ("cells_in_series", "9" * 400, "battery.cells_in_series: integer of 400 digits is beyond the range"),
    ("cells_in_series", "9" * 300, "battery.cells_in_series: 1e+300 is outside the sensible range"),
    ("cells_in_series", "100000", "battery.cells_in_series: 100000 is outside the sensible range"),
    ("mass_kg", "{ value = 2100 }", "vehicle.mass_kg: expected a number"),
    ("mass_kg", '"2100"', "vehicle.mass_kg: expected a number"),
    ("mass_kg", "true", "vehicle.mass_kg: expected a number, got True"),
    ("mass_kg", "nan", "vehicle.mass_kg: must be finite"),
    ("mass_kg", "inf", "vehicle.mass_kg: must be finite"),
    ("ocv_soc", "[" + ", ".join(str(i / 2000) for i in range(2001)) + "]", "at most 1000"),
    ("ocv_cell_v", "[3.3, 3.45, 3.53, 3.6, 3.64, 3.68, 3.72, 3.78, 3.85, 3.93, 4.03, 40.0]", "ocv_cell_v[11]: 40"),
    ("sync_speed_gain_per_s", "250.0", "clutch.sync_speed_gain_per_s: 250 is outside the sensible range [2.5, 100]"),
    ("name", '"' + "x" * 300 + '"', "meta.name: expected one printable line"),
    ("name", '"a\\nb"', "meta.name: expected one printable line"),
])
def test_parameter_values_that_break_the_physics_are_refused(tmp_path, key, value, says):
    text = re.sub(rf"^{key} = .*$", lambda m: f"{key} = {value}", PARAMS_TEXT, count=1, flags=re.M)
    assert text != PARAMS_TEXT
    refused(load_params, _write(tmp_path, text), ParameterError, says)


def test_every_plant_parameter_has_a_sensible_range_the_shipped_file_lies_in():
    p = load_params()
    for section, ranges in RANGES.items():
        obj = getattr(p, section)
        numeric = {f.name for f in fields(obj) if not isinstance(getattr(obj, f.name), bool)}
        assert set(ranges) == numeric, section
        for key, (lo, hi) in ranges.items():
            v = getattr(obj, key)
            assert lo < hi
            assert all(lo <= x <= hi for x in (v if isinstance(v, tuple) else (v,))), (section, key)


def _within_ranges(p: PlantParams) -> None:
    assert isinstance(p, PlantParams)
    for section, ranges in RANGES.items():
        for key, (lo, hi) in ranges.items():
            v = getattr(getattr(p, section), key)
            assert all(lo <= x <= hi and math.isfinite(x) for x in (v if isinstance(v, tuple) else (v,)))


PARAM_TARGETS = toml_targets(PARAMS_TEXT)


@HYP
@given(target=st.sampled_from(PARAM_TARGETS), literal=TOML_LITERAL)
def test_property_a_hostile_parameter_value_loads_within_range_or_is_refused(tmp_path_factory, target, literal):
    f = tmp_path_factory.mktemp("p") / "p.toml"
    f.write_text(replace_value(PARAMS_TEXT, *target, literal))
    loads_or_refuses(load_params, f, ParameterError, _within_ranges)


@HYP
@given(target=st.sampled_from(sorted({(s, o) for s, o, _ in PARAM_TARGETS})), key=st.sampled_from(
    ["zz_typo", "mass_kgs", "peak_torque", "safe_stop", "1"]))
def test_property_an_unknown_parameter_key_is_always_refused(tmp_path_factory, target, key):
    f = tmp_path_factory.mktemp("p") / "p.toml"
    f.write_text(insert_key(PARAMS_TEXT, *target, f"{key} = 1.0"))
    refused(load_params, f, ParameterError, f"unknown key {target[0]}.{key} (allowed: ")


@HYP
@given(edits=EDITS)
def test_property_a_mutated_parameter_file_loads_within_range_or_is_refused(tmp_path_factory, edits):
    f = tmp_path_factory.mktemp("p") / "p.toml"
    f.write_bytes(mutate_bytes(DEFAULT_PARAMS.read_bytes(), edits))
    loads_or_refuses(load_params, f, ParameterError, _within_ranges)


# == the ECU calibration (ecu.toml) =====================================================
@pytest.mark.parametrize("edit, says", [
    # a misspelt key in the supervision would drop a safety check without a word
    (lambda t: t.replace("accel_pedal_pct = [0.0, 100.0]", "acel_pedal_pct = [0.0, 100.0]"),
     "supervision.plausible: unknown signal 'acel_pedal_pct' (input signals: accel_pedal_pct"),
    (lambda t: t.replace("regen_request_nm = 0.0 ", "regen_request = 0.0 "),
     "supervision.substitutes: unknown signal 'regen_request'"),
    (lambda t: t.replace("safe_stop = [", "safe_stops = ["), "unknown key supervision.safe_stops (allowed: "),
    (lambda t: t.replace('safe_stop = ["VEH_Pedals"', 'safe_stop = ["VEH Pedals"'), "'VEH Pedals' is not a message name"),
    (lambda t: t.replace('safe_stop = ["VEH_Pedals"', 'safe_stop = ["BMS_Status", "VEH_Pedals"'), "appears twice"),
    (lambda t: t.replace("road_grade_pct = [-35.0, 35.0]", "road_grade_pct = [-35.0, 35.0, 99.0]"), "expected [min, max]"),
    (lambda t: t.replace("regen_request_nm = 0.0 ", "regen_request_nm = 50.0 "), "outside its own plausible range"),
    (lambda t: t.replace("stuck_time_s = 60.0", "stuck_time = 60.0"), "unknown key observer.stuck_time"),
    (lambda t: t.replace('kind = "constant"\nu_f = 1.0', 'kind = "constant"\nu_f = 1.0\ndt_s = 5.0', 1),
     "unknown key designs.BM3.dt_s (allowed: kind, description, u_f)"),
    (lambda t: t + "\n[extra]\na = 1\n", "unknown section [extra]"),
    (lambda t: t.replace("[meta]\n", '[meta]\nauthor = "x"\n'), "unknown key meta.author"),
    (lambda t: t.replace("[designs.BM1]", '[designs."../../x"]'), "a design name is a letter or digit"),
    (lambda t: t.replace("alpha_per_s = 3.85e-3", "alpha_per_s = " + "9" * 400), "integer of 400 digits"),
    (lambda t: t.replace("alpha_per_s = 3.85e-3", "alpha_per_s = 1e300"), "observer.alpha_per_s: must be <= 0.05"),
    (lambda t: t.replace("alpha_per_s = 3.85e-3", "alpha_per_s = true"), "expected a finite number, got True"),
    (lambda t: t.replace("alpha_per_s = 3.85e-3", "alpha_per_s = {a = 1}"), "expected a finite number"),
    (lambda t: t.replace("alpha_per_s = 3.85e-3", "alpha_per_s = nan"), "expected a finite number, got nan"),
    (lambda t: t.replace("dt_s = 30.0", "dt_s = 1e9"), "designs.BM6.dt_s: must be <= 600"),
    (lambda t: t.replace("miss_periods = 3", "miss_periods = 1e300"), "supervision.miss_periods: must be <= 5"),
    (lambda t: t.replace('description = "front motor only"', "description = [1, 2]"), "designs.BM3.description"),
])
def test_ecu_calibration_typos_and_hostile_values_are_refused(tmp_path, edit, says):
    text = edit(ECU_TEXT)
    assert text != ECU_TEXT
    refused(load_ecu, _write(tmp_path, text, "ecu.toml"), CalibrationError, says)


def test_the_calibration_signal_names_are_input_signals_of_the_dbc():
    from dbc.codec import default_codec
    from firmware_py.can_io import input_messages

    carried = {s for m in input_messages(default_codec()) for s in m.signal_names}
    assert set(SIGNALS) <= carried
    sup = load_ecu().supervision
    assert set(sup.plausible) | set(sup.substitutes) <= set(SIGNALS)


ECU_TARGETS = toml_targets(ECU_TEXT)


def _ecu_ok(c: EcuCalibration) -> None:
    assert isinstance(c, EcuCalibration) and c.strategy in c.designs
    for v in (*vars(c.observer).values(), *vars(c.battery).values(), c.supervision.miss_periods):
        assert math.isfinite(v) and abs(v) < 1e4


@HYP
@given(target=st.sampled_from(ECU_TARGETS), literal=TOML_LITERAL)
def test_property_a_hostile_calibration_value_loads_sensibly_or_is_refused(tmp_path_factory, target, literal):
    f = tmp_path_factory.mktemp("e") / "ecu.toml"
    f.write_text(replace_value(ECU_TEXT, *target, literal))
    loads_or_refuses(load_ecu, f, CalibrationError, _ecu_ok)


@HYP
@given(target=st.sampled_from(sorted({(s, o) for s, o, _ in ECU_TARGETS if s != "designs"})),
       key=st.sampled_from(["zz_typo", "safe_stop_ramp", "accel_pedal", "kind2"]))
def test_property_an_unknown_calibration_key_is_always_refused(tmp_path_factory, target, key):
    f = tmp_path_factory.mktemp("e") / "ecu.toml"
    f.write_text(insert_key(ECU_TEXT, *target, f"{key} = 1.0"))
    refused(load_ecu, f, CalibrationError, key)


@HYP
@given(edits=EDITS)
def test_property_a_mutated_calibration_file_loads_or_is_refused(tmp_path_factory, edits):
    f = tmp_path_factory.mktemp("e") / "ecu.toml"
    f.write_bytes(mutate_bytes(DEFAULT_ECU.read_bytes(), edits))
    loads_or_refuses(load_ecu, f, CalibrationError, _ecu_ok)


# == the .npz files ========================================================================
def _map_arrays() -> dict[str, np.ndarray]:
    return calfile.read_npz(DEFAULT_MAP, "motor map")


def _npy_bytes(header: dict, data: bytes = b"", version=(1, 0)) -> bytes:
    import io

    buf = io.BytesIO()
    (npy.write_array_header_1_0 if version == (1, 0) else npy.write_array_header_2_0)(buf, header)
    return buf.getvalue() + data


def _zip(path: Path, members: dict[str, bytes], compress=zipfile.ZIP_DEFLATED) -> Path:
    with zipfile.ZipFile(path, "w", compress) as z:
        for name, data in members.items():
            z.writestr(name, data)
    return path


def _members(arrays: dict[str, np.ndarray]) -> dict[str, bytes]:
    import io

    out = {}
    for k, a in arrays.items():
        buf = io.BytesIO()
        np.save(buf, a, allow_pickle=True)
        out[k + ".npy"] = buf.getvalue()
    return out


def _forged_shape(path: Path, member: str, shape: tuple, base: dict[str, bytes]) -> Path:
    forged = _npy_bytes({"descr": "<f8", "fortran_order": False, "shape": shape}, b"\0" * 64)
    return _zip(path, {**base, member: forged})


def _zip_bomb(path: Path, member: str, base: dict[str, bytes], megabytes: int = 64) -> Path:
    """A member of ``megabytes`` MB of zeros behind a valid header, ~1000:1 compressed."""
    n = (megabytes << 20) // 8
    header = _npy_bytes({"descr": "<f8", "fortran_order": False, "shape": (n,)})
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for name, data in base.items():
            if name != member:
                z.writestr(name, data)
        with z.open(member, "w", force_zip64=True) as f:
            f.write(header)
            chunk = b"\0" * (1 << 20)
            for _ in range(megabytes):
                f.write(chunk)
    return path


def _forge_directory_size(path: Path, member: str, new_size: int) -> Path:
    """Patch the central directory's uncompressed size of ``member`` (a lying header)."""
    data = bytearray(path.read_bytes())
    name = member.encode()
    at = data.find(b"PK\x01\x02" + b"", 0)
    while at >= 0:
        n_len = struct.unpack_from("<H", data, at + 28)[0]
        if bytes(data[at + 46:at + 46 + n_len]) == name:
            struct.pack_into("<L", data, at + 24, new_size)
            path.write_bytes(bytes(data))
            return path
        at = data.find(b"PK\x01\x02", at + 4)
    raise AssertionError(member)


BASE_MAP = _members(_map_arrays())


def _grid_meta(points: int) -> bytes:
    meta = json.loads(str(_map_arrays()["meta"]))
    meta["uf_grid"] = [i / (points - 1) for i in range(points)]
    return _members({"meta": np.array(json.dumps(meta))})["meta.npy"]


def _meta_with(text: str) -> dict[str, bytes]:
    return {**BASE_MAP, **_members({"meta": np.array(text)})}


MAP_ATTACKS = {
    # a header declaring 1e12 elements: np.load would allocate 8 TB before reading a byte
    "1e12-element shape": (lambda p: _forged_shape(p, "traction_u_f.npy", (10 ** 12,), BASE_MAP), "at most"),
    "8e18-element shape": (lambda p: _forged_shape(p, "traction_u_f.npy", (2 ** 31,) * 2, BASE_MAP), "at most"),
    "shape larger than its data": (lambda p: _forged_shape(p, "traction_u_f.npy", (1000,), BASE_MAP), "header declares"),
    "zip bomb": (lambda p: _zip_bomb(p, "traction_u_f.npy", BASE_MAP), "bytes uncompressed, at most"),
    "forged size": (lambda p: _forge_directory_size(_zip(p, BASE_MAP), "traction_voltage_v.npy", 20 << 20),
                    "a zip bomb"),
    "3000 members": (lambda p: _zip(p, {**BASE_MAP, **{f"x{i}.npy": b"" for i in range(3000)}},
                                    zipfile.ZIP_STORED), "arrays, at most 2048"),
    "a pickle": (lambda p: _zip(p, {**BASE_MAP, **_members({"traction_u_f": np.array([{"a": 1}], dtype=object)})}),
                 "objects, pickles"),
    "a non-.npy member": (lambda p: _zip(p, {**BASE_MAP, "evil.py": b"import os"}), "not an .npy array"),
    "complex axis": (lambda p: _zip(p, {**BASE_MAP, **_members({"traction_voltage_v": np.ones(5, complex)})}),
                     "numbers or text expected"),
    "text axis": (lambda p: _zip(p, {**BASE_MAP, **_members({"traction_voltage_v": np.array(list("abcde"))})}),
                  "traction_voltage_v: expected numbers"),
    "bool axis": (lambda p: _zip(p, {**BASE_MAP, **_members({"traction_voltage_v": np.ones(5, bool)})}),
                  "numbers or text expected"),
    "record axis": (lambda p: _zip(p, {**BASE_MAP, **_members({"traction_voltage_v": np.zeros(5, "f8,i4")})}),
                    "records"),
    "NaN in an axis": (lambda p: _zip(p, {**BASE_MAP, **_members({"traction_voltage_v": np.array(
        [250.0, np.nan, 300, 350, 400])})}), "non-finite"),
    "axis not increasing": (lambda p: _zip(p, {**BASE_MAP, **_members({"traction_voltage_v": np.array(
        [250.0, 250.0, 300, 350, 400])})}), "strictly increasing"),
    "inf in the threshold line": (lambda p: _zip(p, {**BASE_MAP, **_members({"threshold_torque_nm": np.full(41, np.inf)})}),
                                  "finite"),
    # 5000 grid points: the old grid check built a 278 816 x 5000 matrix (11 GB)
    "a u_f grid of 5000 points": (lambda p: _zip(p, {**BASE_MAP, "meta.npy": _grid_meta(5000)}), "meta.uf_grid"),
    "meta NaN": (lambda p: _zip(p, _meta_with('{"format": NaN}')), "NaN is not a number"),
    "meta 1e400": (lambda p: _zip(p, _meta_with('{"format": 1e400}')), "beyond the range"),
    "meta deep": (lambda p: _zip(p, _meta_with("[" * 100_000 + "]" * 100_000)), "not valid JSON"),
    "meta 5000 digits": (lambda p: _zip(p, _meta_with('{"format": ' + "9" * 5000 + "}")), "not valid JSON"),
    "meta 400 digits": (lambda p: _zip(p, _meta_with('{"format": "opener-motor-map/1", "x": ' + "9" * 400 + "}")),
                        "beyond the range"),
    "meta as numbers": (lambda p: _zip(p, {**BASE_MAP, **_members({"meta": np.arange(3.0)})}), "not valid JSON"),
    "not a zip": (lambda p: p.write_bytes(b"PK\x05\x06" + b"\xff" * 18) and p, "not"),
}


@pytest.mark.parametrize("attack", MAP_ATTACKS)
def test_hostile_motor_maps_are_refused_before_allocating(tmp_path, attack):
    make, says = MAP_ATTACKS[attack]
    f = make(tmp_path / "map.npz")
    t0 = time.process_time()
    refused(load_motor_map, f, CalibrationError, says)
    assert time.process_time() - t0 < 5.0


def test_a_directory_or_a_device_is_no_motor_map(tmp_path):
    refused(load_motor_map, tmp_path, CalibrationError, "not a regular file")
    if os.path.exists("/dev/zero"):
        refused(load_motor_map, Path("/dev/zero"), CalibrationError, "not a regular file")
    big = tmp_path / "big.npz"
    with open(big, "wb") as f:
        f.truncate(calfile.MAX_NPZ_BYTES + 1)
    refused(load_motor_map, big, CalibrationError, "at most")


def test_read_npz_returns_what_np_load_does_for_the_shipped_files():
    for path in (DEFAULT_MAP, DEFAULT_PREDICTOR):
        mine = calfile.read_npz(path, "x")
        with np.load(path, allow_pickle=False) as z:
            theirs = {k: z[k] for k in z.files}
        assert list(mine) == list(theirs)
        for k in mine:
            assert mine[k].dtype == theirs[k].dtype and np.array_equal(mine[k], theirs[k]), k


HOSTILE_DTYPES = ["<f8", ">f8", "<f4", "<f2", "<i8", "|u1", "|b1", "<c16", "<U3", "|S3", "<M8[s]", "O", "f8,i4"]


@st.composite
def hostile_array(draw, like: np.ndarray) -> np.ndarray:
    how = draw(st.sampled_from(["dtype", "shape", "value", "value", "empty"]))
    if how == "dtype":
        return np.zeros(like.shape, dtype=draw(st.sampled_from(HOSTILE_DTYPES)))
    if how == "shape":
        shape = tuple(draw(st.lists(st.integers(0, 6), max_size=4)))
        return np.full(shape, draw(st.floats(allow_nan=True)))
    if how == "empty":
        return np.zeros((0,) * like.ndim)
    a = like.astype(float).copy()
    if a.size:
        a.flat[draw(st.integers(0, a.size - 1))] = draw(st.floats())
    return a


MAP_KEYS = sorted(k for k in _map_arrays() if k != "meta")


@HYP
@given(data=st.data())
def test_property_a_motor_map_with_a_hostile_array_loads_or_is_refused(tmp_path_factory, data):
    arrays = _map_arrays()
    key = data.draw(st.sampled_from(MAP_KEYS))
    arrays[key] = data.draw(hostile_array(arrays[key]))
    f = tmp_path_factory.mktemp("m") / "map.npz"
    _zip(f, _members(arrays), zipfile.ZIP_STORED)
    loads_or_refuses(load_motor_map, f, CalibrationError, lambda m: isinstance(m, MotorMap))


JSON_VALUE = st.recursive(
    st.one_of(st.none(), st.booleans(), st.floats(), st.integers(-(10 ** 400), 10 ** 400), st.text(max_size=10)),
    lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=5), inner, max_size=4)),
    max_leaves=10)
META_KEYS = ["uf_grid", "envelope", "plant", "plant_version", "plant_params_sha256", "units", "format"]


@HYP
@given(key=st.sampled_from(META_KEYS), value=JSON_VALUE, sub=st.sampled_from(["", "peak_torque_nm", "max_speed_rpm"]))
def test_property_hostile_motor_map_metadata_loads_or_is_refused(tmp_path_factory, key, value, sub):
    arrays = _map_arrays()
    meta = json.loads(str(arrays["meta"]))
    if key == "envelope" and sub:
        meta["envelope"][sub] = value
    else:
        meta[key] = value
    arrays["meta"] = np.array(json.dumps(meta))
    f = tmp_path_factory.mktemp("m") / "map.npz"
    _zip(f, _members(arrays), zipfile.ZIP_STORED)
    loads_or_refuses(load_motor_map, f, CalibrationError, lambda m: isinstance(m, MotorMap))


@HYP
@given(edits=EDITS)
def test_property_a_mutated_motor_map_file_loads_or_is_refused(tmp_path_factory, edits):
    f = tmp_path_factory.mktemp("m") / "map.npz"
    f.write_bytes(mutate_bytes(MAP_BYTES, edits))
    loads_or_refuses(load_motor_map, f, CalibrationError, lambda m: isinstance(m, MotorMap))


# -- the predictor file ------------------------------------------------------------------
def _predictor_members(meta_edit=None, arrays_edit=None) -> dict[str, bytes]:
    arrays = calfile.read_npz(DEFAULT_PREDICTOR, "predictor file")
    meta = json.loads(str(arrays["meta"]))
    if meta_edit:
        meta_edit(meta)
    arrays["meta"] = np.array(json.dumps(meta))
    if arrays_edit:
        arrays_edit(arrays)
    return _members(arrays)


def _dup_first(meta):
    meta["networks"].append(dict(meta["networks"][0]))


PREDICTOR_ATTACKS = {
    "1e12-element weights": (lambda p: _forged_shape(p, "h4.w1.npy", (10 ** 12, 7), _predictor_members()), "at most"),
    "horizon 1e9 s": (lambda p: _zip(p, _predictor_members(lambda m: m["networks"][0].update(horizon_s=1e9))),
                      "horizon_s must lie in (0, 60]"),
    "horizon true": (lambda p: _zip(p, _predictor_members(lambda m: m["networks"][0].update(horizon_s=True))),
                     "horizon_s must lie"),
    "a network twice": (lambda p: _zip(p, _predictor_members(_dup_first)), "a second network"),
    "5000 hidden units": (lambda p: _zip(p, _predictor_members(arrays_edit=lambda a: a.update(
        {"h4.w1": np.zeros((5000, 7)), "h4.b1": np.zeros(5000), "h4.w2": np.zeros(5000)}))), "hidden units"),
    "text weights": (lambda p: _zip(p, _predictor_members(arrays_edit=lambda a: a.update({"h4.b2": np.array("x")}))),
                     "expected finite numbers"),
    "300 networks": (lambda p: _zip(p, _predictor_members(lambda m: m.update(networks=m["networks"] * 20))),
                     "at most 256"),
}


@pytest.mark.parametrize("attack", PREDICTOR_ATTACKS)
def test_hostile_predictor_files_are_refused(tmp_path, attack):
    make, says = PREDICTOR_ATTACKS[attack]
    refused(load_predictors, make(tmp_path / "p.npz"), CalibrationError, says)


@HYP
@given(edits=EDITS)
def test_property_a_mutated_predictor_file_loads_or_is_refused(tmp_path_factory, edits):
    f = tmp_path_factory.mktemp("m") / "p.npz"
    f.write_bytes(mutate_bytes(DEFAULT_PREDICTOR.read_bytes(), edits))
    loads_or_refuses(load_predictors, f, CalibrationError, lambda s: isinstance(s, PredictorSet))


# == courses =================================================================================
@pytest.mark.parametrize("edit, says", [
    (lambda t: t.replace("straight_limit_kmh", "straight_limit_kph"), "unknown key straight_limit_kph (allowed: "),
    (lambda t: t.replace("radius_m = 80", "radius = 80", 1), "segment 2: unknown key radius"),
    (lambda t: t.replace("length_m = 119\n", "length_m = 119\nturn = \"left\"\n", 1), "turn belongs to a curve"),
    (lambda t: t.replace('turn = "left"', "turn = {a = 1}", 1), "turn must be left or right"),
    (lambda t: t.replace('name = "course1"', "name = [1]"), "name must be one line of text"),
    (lambda t: t + "[[segment]]\nlength_m = 1\n" * 2000, "at most 2000"),
    (lambda t: t + "[[segment]]\nradius_m = 100000\nangle_deg = 360\n", "longer than 100 km"),
    (lambda t: t.replace("accel_ms2 = 2.2", "accel_ms2 = " + "9" * 400), "integer of 400 digits"),
    (lambda t: t.replace("accel_ms2 = 2.2", "accel_ms2 = nan"), "accel_ms2 must be a number"),
])
def test_hostile_courses_are_refused(tmp_path, edit, says):
    text = edit(COURSE_TEXT)
    assert text != COURSE_TEXT
    refused(load_course_file, _write(tmp_path, text), CourseError, says)


COURSE_TARGETS = toml_targets(COURSE_TEXT)


def _course_ok(c: Course) -> None:
    assert isinstance(c, Course) and 1 <= len(c.curvature) <= 100_001
    assert np.all(np.isfinite(c.curvature)) and np.all(np.abs(c.grade_pct) <= 30)


@HYP
@given(target=st.sampled_from(COURSE_TARGETS), literal=TOML_LITERAL)
def test_property_a_hostile_course_value_loads_or_is_refused(tmp_path_factory, target, literal):
    f = tmp_path_factory.mktemp("c") / "c.toml"
    f.write_text(replace_value(COURSE_TEXT, *target, literal))
    loads_or_refuses(load_course_file, f, CourseError, _course_ok)


@HYP
@given(edits=EDITS)
def test_property_a_mutated_course_loads_or_is_refused(tmp_path_factory, edits):
    f = tmp_path_factory.mktemp("c") / "c.toml"
    f.write_bytes(mutate_bytes(COURSE_TEXT.encode(), edits))
    loads_or_refuses(load_course_file, f, CourseError, _course_ok)


@HYP
@given(seg=st.integers(-1, 15), key=st.sampled_from(["zz_typo", "radius", "angle", "grade", "length"]))
def test_property_an_unknown_course_key_is_always_refused(tmp_path_factory, seg, key):
    text = insert_key(COURSE_TEXT, "", 0, f"{key} = 1") if seg < 0 else insert_key(COURSE_TEXT, "segment", seg, f"{key} = 1")
    f = tmp_path_factory.mktemp("c") / "c.toml"
    f.write_text(text)
    refused(load_course_file, f, CourseError, f"unknown key {key} (allowed: ")


# == fault scenarios: the file reading only (what a fault means is faults.py's own test) ====
@HYP
@given(edits=EDITS)
def test_property_a_mutated_scenario_file_loads_or_is_refused(tmp_path_factory, edits):
    f = tmp_path_factory.mktemp("s") / "s.toml"
    f.write_bytes(mutate_bytes(SCENARIO_TEXT.encode(), edits))
    loads_or_refuses(load_scenario, f, FaultError)


# == cycles ====================================================================================
def _cycle(tmp_path, text: str | bytes, name="c.csv") -> Path:
    f = tmp_path / name
    f.write_bytes(text if isinstance(text, bytes) else text.encode())
    return f


@pytest.mark.parametrize("text, says", [
    ("time_s,speed_kmh\n0,0\n1," + "9" * (200 << 10) + "\n", "line 3: longer than 1024 characters"),  # csv.Error before
    ("time_s,speed_kmh\n0,0\n1000000000000,0\n", "line 3: time 1e+12 s beyond 86400 s"),   # 728 TiB before
    ("time_s,speed_kmh\n0,0\nnan,0\n", "line 3: time_s is not finite: 'nan'"),
    ("time_s,speed_kmh\n0,0\n-inf,0\n", "line 3: time_s is not finite"),
    ("time_s,speed_kmh\n0,0\n2,0\n1,0\n", "line 4: time not increasing (2 s then 1 s)"),
    ("time_s,speed_kmh\n0,0\n1,1e9\n", "line 3: speed 1e+09 km/h above 250 km/h"),
    ("time_s,speed_kmh\n0,0\n1,-5\n", "line 3: negative speed -5 km/h"),
    ("time_s,speed_kmh,grade_pct\n0,0,0\n1,0,1e300\n", "line 3: grade 1e+300 % beyond ±30 %"),
    ("time_s,speed_kmh\n0,0\n1,\"0\x00\"\n", "line 3: speed_kmh is not a number: '0\\x00'"),
    ("time_s,speed_kmh\n0,0\n1,0\x00\n", "line 3: speed_kmh is not a number: '0\\x00'"),
    ("time_s,speed_kmh\n0,0\n1," + "9" * 500 + "\n", "line 3: speed_kmh is not finite"),
    ("time_s,speed_kmh\n0,0\n1,abc" + "x" * 900 + "\n", "speed_kmh is not a number: 'abcxxx"),
    ("time_s,speed_kmh,time_s\n0,0,5\n1,0,6\n", "line 1: column 'time_s' appears twice"),
])
def test_hostile_cycle_rows_are_refused_with_file_and_line(tmp_path, text, says):
    refused(load_cycle_file, _cycle(tmp_path, text), CycleError, says)


def test_a_50_mb_cycle_file_and_an_endless_one_are_refused_unread(tmp_path):
    f = _cycle(tmp_path, b"time_s,speed_kmh\n0," + b"9" * (50 << 20) + b"\n")
    t0 = time.process_time()
    refused(load_cycle_file, f, CycleError, "larger than")
    if os.path.exists("/dev/zero"):
        refused(load_cycle_file, Path("/dev/zero"), CycleError, "larger than")
    assert time.process_time() - t0 < 5.0


def test_the_row_cap_also_holds_where_the_quick_count_does_not_look(tmp_path, monkeypatch):
    monkeypatch.setattr(cycles, "MAX_CYCLE_ROWS", 5)
    rows = "".join(f"{i},0\r" for i in range(10))    # \r line ends: no '\n' to count
    refused(load_cycle_file, _cycle(tmp_path, "time_s,speed_kmh\r" + rows), CycleError, "more than 5 data rows")


def test_a_cycle_or_course_cannot_be_cut_at_nan_nor_a_cycle_repeated_past_a_day():
    from vehicle_sim.driving.courses import CourseRun, TrackVariation, get_course

    with pytest.raises(CourseError, match="duration must be > 0"):
        CourseRun(get_course("1"), TrackVariation()).truncated(float("nan"))
    c = cycles.get_cycle("udds")
    with pytest.raises(CycleError, match="duration must be > 0"):
        c.truncated(float("nan"))
    with pytest.raises(CycleError, match="repeats last longer"):
        c.repeated(10 ** 6)
    assert c.truncated(float("inf")) is c


def _cycle_ok(c: Cycle) -> None:
    assert isinstance(c, Cycle) and 2 <= len(c.time_s) <= cycles.MAX_CYCLE_ROWS
    for a in (c.time_s, c.speed_kmh, c.grade_pct):
        assert a.dtype == np.float64 and np.all(np.isfinite(a))
    assert c.time_s[0] >= 0 and c.time_s[-1] <= cycles.MAX_CYCLE_S and np.all(np.diff(c.time_s) > 0)
    assert np.all((c.speed_kmh >= 0) & (c.speed_kmh <= 250)) and np.all(np.abs(c.grade_pct) <= 30)


CSV_FIELD = st.one_of(
    st.floats().map(repr), st.integers(-(10 ** 30), 10 ** 30).map(str),
    st.sampled_from(["", " ", "1e999", "-0", "0x10", "1_000", "NaN", "+inf", "1e308", "86400", "86401", '"1"',
                     "0\x00", "\u0661", " 5 ", "5e-324"]),
    st.text(max_size=6),
)


@HYP
@given(header=st.sampled_from(["time_s,speed_kmh", "time_s,speed_kmh,grade_pct", "speed_kmh,time_s", "time_s",
                               "time_s,speed_kmh,grade_pct,x", "\ufefftime_s,speed_kmh"]),
       rows=st.lists(st.lists(CSV_FIELD, min_size=1, max_size=4), max_size=10))
def test_property_a_cycle_of_hostile_fields_loads_sensibly_or_is_refused(tmp_path_factory, header, rows):
    text = header + "\n" + "".join(",".join(r) + "\n" for r in rows)
    f = tmp_path_factory.mktemp("y") / "c.csv"
    f.write_bytes(text.encode("utf-8", "surrogatepass"))
    loads_or_refuses(load_cycle_file, f, CycleError, _cycle_ok)


@HYP
@given(steps=st.lists(st.tuples(st.floats(-1, 1e13), st.floats(-10, 1e10), st.floats(-100, 100)),
                      min_size=1, max_size=12))
def test_property_a_well_formed_cycle_with_hostile_numbers_loads_sensibly_or_is_refused(tmp_path_factory, steps):
    t, rows = 0.0, ["time_s,speed_kmh,grade_pct", "0,0,0"]
    for dt, v, g in steps:
        t += dt
        rows.append(f"{t!r},{v!r},{g!r}")
    f = tmp_path_factory.mktemp("y") / "c.csv"
    f.write_text("\n".join(rows) + "\n")
    loads_or_refuses(load_cycle_file, f, CycleError, _cycle_ok)


@HYP
@given(edits=EDITS)
def test_property_a_mutated_shipped_cycle_loads_sensibly_or_is_refused(tmp_path_factory, edits):
    f = tmp_path_factory.mktemp("y") / "c.csv"
    f.write_bytes(mutate_bytes(CYCLE_TEXT.encode(), edits))
    loads_or_refuses(load_cycle_file, f, CycleError, _cycle_ok)


# == memory and time: opener simulate on every bomb, under RLIMIT_AS ===========================
MEMORY_CAP = 1 << 30      # 1 GiB of address space (a valid one-second simulate needs < 400 MiB)
TIME_CAP_S = 60.0         # per run, on a loaded 2-core machine; each takes a few seconds

# One interpreter imports opener once, then forks a child per case; each child sets
# RLIMIT_AS before it runs opener's main(argv) and writes its stderr to a file.
FORK_SERVER = r"""
import json, os, resource, signal, sys, time, traceback
cases, cap, out_dir = json.loads(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
from vehicle_sim.commands import main
results = {}
for name, argv, limit in cases:
    err = os.path.join(out_dir, name + ".err")
    t0 = time.monotonic()
    pid = os.fork()
    if pid == 0:
        rc = 99
        try:
            resource.setrlimit(resource.RLIMIT_AS, (cap, cap))
            os.dup2(os.open(err, os.O_WRONLY | os.O_CREAT | os.O_TRUNC), 2)
            os.dup2(os.open(os.devnull, os.O_WRONLY), 1)
            rc = main(argv)
        except BaseException:
            traceback.print_exc()
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(rc)
    status = None
    while time.monotonic() - t0 < limit:
        done, st = os.waitpid(pid, os.WNOHANG)
        if done:
            status = os.WEXITSTATUS(st) if os.WIFEXITED(st) else -os.WTERMSIG(st)
            break
        time.sleep(0.02)
    else:
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        status = "timeout"
    results[name] = {"status": status, "elapsed": time.monotonic() - t0, "stderr": open(err).read()}
print(json.dumps(results))
"""

SIM = ["simulate", "--duration", "1", "--no-reference"]


def _bombs(d: Path) -> dict[str, tuple[list[str], str]]:
    """name -> (opener argv, what the one line must say)."""
    (d / "rows.csv").write_bytes(b"time_s,speed_kmh\n" + b"0,0\n" * 3_000_000)
    (d / "late.csv").write_text("time_s,speed_kmh\n0,0\n1000000000000,0\n")
    (d / "field.csv").write_bytes(b"time_s,speed_kmh\n0," + b"9" * (50 << 20) + b"\n")
    (d / "deep.toml").write_text("a = " + "[" * 50_000 + "]" * 50_000)
    (d / "torque.toml").write_text(PARAMS_TEXT.replace("peak_torque_nm = 210.0", "peak_torque_nm = 1e300"))
    (d / "digits.toml").write_text(ECU_TEXT.replace("alpha_per_s = 3.85e-3", "alpha_per_s = " + "9" * 400))
    (d / "typo.toml").write_text(ECU_TEXT.replace("accel_pedal_pct = [0.0, 100.0]", "acel_pedal_pct = [0.0, 100.0]"))
    (d / "dotted.toml").write_text("a." * 100_000 + "b = 1\n")
    _forged_shape(d / "shape.npz", "traction_u_f.npy", (10 ** 12,), BASE_MAP)
    _zip_bomb(d / "bomb.npz", "recuperation_u_f.npy", BASE_MAP, megabytes=100)
    _zip(d / "grid.npz", {**BASE_MAP, "meta.npy": _grid_meta(5000)})
    _forged_shape(d / "pred.npz", "h4.w1.npy", (10 ** 12, 7), _predictor_members())
    return {
        "valid run": (["simulate", "--cycle", "nedc", "--duration", "1", "--no-reference"], ""),
        "3 M cycle rows": ([*SIM, "--cycle-file", str(d / "rows.csv")], "data rows"),
        "cycle to 1e12 s": (["simulate", "--no-reference", "--cycle-file", str(d / "late.csv")], "beyond 86400 s"),
        "50 MB cycle field": ([*SIM, "--cycle-file", str(d / "field.csv")], "larger than"),
        "deep params": ([*SIM, "--cycle", "nedc", "--params", str(d / "deep.toml")], "nested too deeply"),
        "1e300 Nm params": ([*SIM, "--cycle", "nedc", "--params", str(d / "torque.toml")], "sensible range"),
        "400-digit calibration": ([*SIM, "--cycle", "nedc", "--strategy", "BM13", "--ecu-calibration", str(d / "digits.toml")], "digits"),
        "misspelt plausible": ([*SIM, "--cycle", "nedc", "--strategy", "BM13", "--ecu-calibration", str(d / "typo.toml")], "unknown signal"),
        "dotted course": ([*SIM, "--course-file", str(d / "dotted.toml")], "dotted key"),
        "1e12-element map": ([*SIM, "--cycle", "nedc", "--strategy", "BM13", "--motor-map", str(d / "shape.npz")], "at most"),
        "100 MB zip bomb map": ([*SIM, "--cycle", "nedc", "--strategy", "BM13", "--motor-map", str(d / "bomb.npz")], "at most"),
        "5000-point grid": ([*SIM, "--cycle", "nedc", "--strategy", "BM13", "--motor-map", str(d / "grid.npz")], "meta.uf_grid"),
        "1e12-element predictor": ([*SIM, "--cycle", "nedc", "--strategy", "PRED4", "--predictor", str(d / "pred.npz")],
                                   "at most"),
    }


@pytest.fixture(scope="module")
def bomb_runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("bombs")
    bombs = _bombs(d)
    cases = [(re.sub(r"\W+", "_", name), argv, TIME_CAP_S) for name, (argv, _) in bombs.items()]
    env = {**os.environ, "PYTHONPATH": str(WORKTREE), "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-c", FORK_SERVER, json.dumps(cases), str(MEMORY_CAP), str(d)],
                          capture_output=True, text=True, timeout=TIME_CAP_S * len(cases) + 60, env=env, cwd=d)
    assert proc.returncode == 0, proc.stderr
    results = json.loads(proc.stdout.strip().splitlines()[-1])
    return {name: (results[re.sub(r"\W+", "_", name)], argv, says) for name, (argv, says) in bombs.items()}


BOMB_NAMES = ["valid run", "3 M cycle rows", "cycle to 1e12 s", "50 MB cycle field", "deep params", "1e300 Nm params",
              "400-digit calibration", "misspelt plausible", "dotted course", "1e12-element map", "100 MB zip bomb map",
              "5000-point grid", "1e12-element predictor"]


@pytest.mark.parametrize("name", BOMB_NAMES)
def test_memory_capped_opener_answers_every_bomb_with_one_line_and_exit_2(bomb_runs, name):
    result, argv, says = bomb_runs[name]
    err = result["stderr"]
    assert result["status"] != "timeout" and result["elapsed"] < TIME_CAP_S, result
    assert "Traceback" not in err and "MemoryError" not in err, err
    if name == "valid run":   # the cap leaves room for a real run: the bombs are refused, not starved
        assert result["status"] == 0, err
        return
    assert result["status"] == 2, result
    line = err.strip()
    assert len(line.splitlines()) == 1 and line.startswith("opener simulate: error: ") and says in line, line
    assert any(a in line for a in argv if "/" in a), line   # it names the file


def test_dataclasses_of_the_loaders_stay_plain():
    """The loaders return frozen dataclasses whose numbers are Python floats (not numpy scalars)."""
    p = load_params()
    for section in RANGES:
        obj = getattr(p, section)
        assert is_dataclass(obj)
        for f in fields(obj):
            v = getattr(obj, f.name)
            assert type(v) in (float, int, bool, tuple), (section, f.name)
    assert tomllib.loads(PARAMS_TEXT)["vehicle"]["mass_kg"] == p.vehicle.mass_kg
