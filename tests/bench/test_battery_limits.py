"""The closed loop stays inside the BMS's power limits on every shipped cycle and course.

The plant publishes the pack's charge and discharge limits (BMS_Limits) and does not
enforce them: it counts every 10 ms step whose battery power exceeded the limit it had
published at the start of that step (a real pack would deliver it, at a cost in life).
Keeping inside them is the energy manager's job (firmware_py/core/limits.py, planning within
95 % of them); this runs the ECU, BM13 as calibrated, in the physical set-up
(synchronisation on, thermal plant from 25 °C) from the shipped 80 % SOC.
"""

import pytest

from firmware_py.core.calibration import load_calibration
from vehicle_sim.bench.offline.ecu_adapter import ecu_factory
from vehicle_sim.driving import courses
from vehicle_sim.driving.courses import CourseRun, TrackVariation, get_course
from vehicle_sim.driving.cycles import BUILTIN, get_cycle
from vehicle_sim.loop.runner import run_offline
from vehicle_sim.plant.model import PlantOptions

CASES = [("cycle", c) for c in BUILTIN] + [("course", c) for c in courses.BUILTIN]


@pytest.fixture(scope="module")
def calibration():
    return load_calibration()


@pytest.mark.slow
@pytest.mark.parametrize("kind,name", CASES, ids=[f"{k}-{n}" for k, n in CASES])
def test_bm13_never_exceeds_the_bms_limits(kind, name, calibration, params):
    drive = get_cycle(name) if kind == "cycle" else CourseRun(get_course(name), TrackVariation(seed=0))
    r = run_offline(drive, ecu_factory(calibration, "BM13"), params, PlantOptions())
    m = r.metrics
    assert m["battery_limit_violations"] == 0, (name, m["battery_limit_violations"])
    # ...and not by failing to drive: the cycle was followed (a course has no trace to follow).
    if kind == "cycle":
        assert m["speed_rms_error_kmh"] < 1.0
    assert m["distance_km"] > 1.0


@pytest.mark.slow
def test_the_count_is_alive_where_the_ecu_cannot_keep_inside(calibration, params):
    # At 12 % SOC the discharge limit is 72 kW; US06's accelerations ask for more, and the
    # ECU's conversion of a power limit into torque (a fixed efficiency of 0.9) lets some
    # through: the count this test file asserts zero elsewhere is then not zero.
    r = run_offline(get_cycle("us06").truncated(200.0), ecu_factory(calibration, "BM13"), params,
                    PlantOptions(initial_soc=0.12))
    assert r.metrics["battery_limit_violations"] > 30   # plant 1.1.0: 61 of 20 000 steps (1.0.0: over 100)
