"""`opener` as a user runs it: output shapes (a fresh interpreter) and one-line errors (in this process)."""

import json

KEYS = {"cycle", "policy", "duration_s", "distance_km", "dsoc_pct", "energy_kwh", "kwh_per_100km",
        "switches", "switches_per_s", "min_dt_s", "speed_rms_error_kmh", "wall_s"}


def test_cycles_lists_all(opener_process):
    p = opener_process("cycles", "--json")
    assert p.returncode == 0
    names = {c["name"] for c in json.loads(p.stdout)}
    assert {"nedc", "ftp75", "udds", "hwfet", "us06", "wltc3b", "artemis-urban"} <= names


def test_simulate_json_has_the_keys(opener_process):
    p = opener_process("simulate", "--cycle", "nedc", "--duration", "120", "--policy", "oracle", "--json")
    assert p.returncode == 0, p.stderr
    obj = json.loads(p.stdout)
    assert set(obj) >= KEYS
    assert obj["cycle"] == "nedc" and obj["policy"] == "oracle" and obj["duration_s"] == 120.0
    assert obj["dsoc_pct"] > 0 and obj["distance_km"] > 0.3


def test_simulate_table(opener_process):
    p = opener_process("simulate", "--cycle", "udds", "--duration", "60", "--no-reference")
    assert p.returncode == 0
    assert "ΔSOC" in p.stdout and "#switches" in p.stdout


def test_unknown_cycle_is_one_line(one_line_error, opener):
    one_line_error(opener("simulate", "--cycle", "nope"), "unknown cycle 'nope'")


def test_bad_cycle_file_is_one_line(tmp_path, one_line_error, opener):
    f = tmp_path / "c.csv"
    f.write_text("time_s,speed_kmh\n0,0\n1,x\n")
    one_line_error(opener("simulate", "--cycle-file", str(f)), str(f), "line 3")


def test_bad_parameter_file_is_one_line(tmp_path, one_line_error, opener):
    f = tmp_path / "p.toml"
    f.write_text("[meta]\nname = 'x'\n")
    one_line_error(opener("simulate", "--cycle", "nedc", "--params", str(f)), str(f), "missing")


def test_bad_duration_and_soc(one_line_error, opener):
    one_line_error(opener("simulate", "--cycle", "nedc", "--duration", "-5"), "duration must be > 0")
    one_line_error(opener("simulate", "--cycle", "nedc", "--soc", "2"), "--soc")
