"""Software in the loop: the real ECU code against the plant (thesis ch. 3 set-up)."""

import json

import pytest

from vehicle_sim.bench.studies.designs import ORACLE, Job, add_improvements, run_jobs
from vehicle_sim.plant.model import PlantOptions

THESIS = PlantOptions(sync=False, hold_temperatures_c=60.0)


@pytest.fixture(scope="module")
def results():
    jobs = [Job(c, d, THESIS) for c in ("nedc", "ftp75", "artemis-urban") for d in (ORACLE, "BM1")]
    jobs += [Job("ftp75", d, THESIS) for d in ("BM2", "BM5", "BM13", "BM9")]
    res = run_jobs(jobs, 2)
    add_improvements(res)
    return res


@pytest.mark.slow
@pytest.mark.parametrize("cycle", ["nedc", "ftp75", "artemis-urban"])
def test_bm1_table_within_0_2_percent_of_the_plant_oracle(results, cycle):
    o, b = results[(cycle, ORACLE)], results[(cycle, "BM1")]
    assert b["energy_kwh"] == pytest.approx(o["energy_kwh"], rel=0.002)


@pytest.mark.slow
def test_bm13_halves_the_switches_of_bm2_at_almost_its_energy(results):
    b2, b13 = results[("ftp75", "BM2")], results[("ftp75", "BM13")]
    assert b13["switches"] <= 0.5 * b2["switches"]
    assert abs(b13["dsoc_imp_pct"] - b2["dsoc_imp_pct"]) <= 0.5
    assert b13["min_dt_s"] > 1.0 and b2["min_dt_s"] < 0.5


@pytest.mark.slow
def test_designs_rank_as_in_the_thesis(results):
    imp = {d: results[("ftp75", d)]["dsoc_imp_pct"] for d in ("BM1", "BM2", "BM9", "BM13")}
    assert all(v > 3.0 for v in imp.values())                   # every design beats 50:50 clearly
    assert imp["BM9"] < imp["BM2"] and imp["BM13"] < imp["BM2"]  # calibration costs a little energy
    t9 = results[("ftp75", "BM9")]
    assert t9["min_dt_s"] >= 5.0 - 1e-6                         # time hysteresis ΔT = 5 s


def test_simulate_with_a_strategy_json(opener_process):
    p = opener_process("simulate", "--cycle", "nedc", "--duration", "150", "--strategy", "bm13", "--json")
    assert p.returncode == 0, p.stderr
    obj = json.loads(p.stdout)
    assert obj["strategy"] == "BM13" and obj["cycle"] == "nedc" and "dsoc_imp_pct" in obj
    for k in ("duration_s", "distance_km", "dsoc_pct", "energy_kwh", "kwh_per_100km", "switches",
              "switches_per_s", "min_dt_s", "speed_rms_error_kmh", "wall_s"):
        assert k in obj


def test_unknown_strategy_and_bad_calibration_are_one_line(tmp_path, one_line_error, opener):
    one_line_error(opener("simulate", "--cycle", "nedc", "--strategy", "BM99"), "unknown strategy 'BM99'")
    bad = tmp_path / "ecu.toml"
    bad.write_text("[meta]\n")
    one_line_error(opener("simulate", "--cycle", "nedc", "--strategy", "BM2", "--ecu-calibration", str(bad)),
                   str(bad), "missing section")
    m = tmp_path / "map.npz"
    m.write_bytes(b"PK\x03\x04 truncated")
    one_line_error(opener("simulate", "--cycle", "nedc", "--strategy", "BM2", "--motor-map", str(m)),
                   str(m), "not a readable motor map")
