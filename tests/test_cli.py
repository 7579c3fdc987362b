"""`opener` as a user runs it: output shapes and one-line errors."""

import json

from conftest import assert_one_line_error, run_cli

KEYS = {"cycle", "policy", "duration_s", "distance_km", "dsoc_pct", "energy_kwh", "kwh_per_100km",
        "switches", "switches_per_s", "min_dt_s", "speed_rms_error_kmh", "wall_s"}


def test_cycles_lists_all():
    p = run_cli("cycles", "--json")
    assert p.returncode == 0
    names = {c["name"] for c in json.loads(p.stdout)}
    assert {"nedc", "ftp75", "udds", "hwfet", "us06", "wltc3b", "artemis-urban"} <= names


def test_simulate_json_has_the_keys():
    p = run_cli("simulate", "--cycle", "nedc", "--duration", "120", "--policy", "oracle", "--json")
    assert p.returncode == 0, p.stderr
    obj = json.loads(p.stdout)
    assert KEYS <= set(obj)
    assert obj["cycle"] == "nedc" and obj["policy"] == "oracle" and obj["duration_s"] == 120.0
    assert obj["dsoc_pct"] > 0 and obj["distance_km"] > 0.3


def test_simulate_table():
    p = run_cli("simulate", "--cycle", "udds", "--duration", "60", "--no-reference")
    assert p.returncode == 0
    assert "ΔSOC" in p.stdout and "#switches" in p.stdout


def test_unknown_cycle_is_one_line():
    assert_one_line_error(run_cli("simulate", "--cycle", "nope"), "unknown cycle 'nope'")


def test_bad_cycle_file_is_one_line(tmp_path):
    f = tmp_path / "c.csv"
    f.write_text("time_s,speed_kmh\n0,0\n1,x\n")
    assert_one_line_error(run_cli("simulate", "--cycle-file", str(f)), str(f), "line 3")


def test_bad_parameter_file_is_one_line(tmp_path):
    f = tmp_path / "p.toml"
    f.write_text("[meta]\nname = 'x'\n")
    assert_one_line_error(run_cli("simulate", "--cycle", "nedc", "--params", str(f)), str(f), "missing")


def test_bad_duration_and_soc():
    assert_one_line_error(run_cli("simulate", "--cycle", "nedc", "--duration", "-5"), "duration must be > 0")
    assert_one_line_error(run_cli("simulate", "--cycle", "nedc", "--soc", "2"), "--soc")
