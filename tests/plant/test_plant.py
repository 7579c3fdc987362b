"""The plant's step API: explicit state, determinism, and physics at the step level."""

import copy
import math
import threading

import pytest

from vehicle_sim.bench.offline.simulate import policy_factory
from vehicle_sim.driving.cycles import get_cycle
from vehicle_sim.loop.runner import run_offline
from vehicle_sim.plant.model import STATE_FIELDS, Plant, PlantInputs, PlantOptions


def test_step_is_a_pure_function_of_state_and_inputs(params):
    plant = Plant(params)
    s0 = plant.initial_state()
    s0.v = 12.0
    u = PlantInputs(30.0, 0.0, 40.0, 40.0, True, False, 2.0)
    before = copy.deepcopy(s0)
    a, sa = plant.step(s0, u, 0.01)
    b, sb = plant.step(s0, u, 0.01)
    assert [getattr(s0, f) for f in STATE_FIELDS] == [getattr(before, f) for f in STATE_FIELDS]  # input untouched
    assert [getattr(a, f) for f in STATE_FIELDS] == [getattr(b, f) for f in STATE_FIELDS]      # bit for bit
    assert sa == sb



def test_the_step_after_esp_request_is_the_step_without_it(params):
    """The plant reuses ESP-hev's answer of esp_request for the same state and pedal:
    a step is bit for bit the same with and without the question asked first, and a state
    changed after the question (a test, a fault injector) is worked out afresh."""
    s0 = Plant(params).initial_state()
    s0.v, s0.soc = 15.0, 0.85
    u = PlantInputs(0.0, 20.0, -60.0, -60.0, True, False, -1.5)
    asked = Plant(params)
    a_req, regen = asked.esp_request(s0, u.brake_pedal_pct)
    assert a_req > 0.0 and regen < 0.0
    a, sa = asked.step(s0, u, 0.01)
    b, sb = Plant(params).step(s0, u, 0.01)
    assert [getattr(a, f) for f in STATE_FIELDS] == [getattr(b, f) for f in STATE_FIELDS]
    assert sa == sb and sa.regen_request_nm == regen

    changed = Plant(params)
    changed.esp_request(s0, u.brake_pedal_pct)
    s1 = copy.deepcopy(s0)
    s0.soc = 0.995  # the same object, all but full: the charge limit cuts the recuperation request
    c, sc = changed.step(s0, u, 0.01)
    d, sd = Plant(params).step(s0, u, 0.01)
    assert sc == sd and sc.regen_request_nm != sa.regen_request_nm
    assert [getattr(c, f) for f in STATE_FIELDS] == [getattr(d, f) for f in STATE_FIELDS]
    assert s1.soc == 0.85

def test_acceleration_matches_eq_2_1(params):
    plant = Plant(params, PlantOptions(sync=False, hold_temperatures_c=60.0))
    s = plant.initial_state()
    s.v = 10.0
    s.m_front = s.m_rear = 50.0  # already at the commanded torque: no lag in this step
    s1, _ = plant.step(s, PlantInputs(20.0, 0.0, 50.0, 50.0, True, False, 0.0), 0.01)
    lon = plant.lon
    roll, _ = lon.grade_forces(0.0)
    f = 2 * lon.wheel_force(50.0) - lon.aero(10.0) - roll
    assert (s1.v - 10.0) / 0.01 == pytest.approx(f / lon.equivalent_mass(True), rel=1e-9)
    assert s1.x == pytest.approx(0.01 * (10.0 + s1.v) / 2)


def test_first_order_torque_dynamics(params):
    plant = Plant(params, PlantOptions(sync=False, hold_temperatures_c=60.0))
    s = plant.initial_state()
    s.v = 5.0
    tau = params.driveline.torque_time_constant_s
    for _ in range(int(round(tau / 0.01))):
        s, _ = plant.step(s, PlantInputs(0.0, 0.0, 100.0, 100.0, True, False), 0.01)
    assert s.m_rear == pytest.approx(100.0 * (1 - math.exp(-1)), rel=1e-6)  # 63 % after one time constant


def test_torque_commands_are_clamped_to_the_envelope_and_nan_ignored(params):
    plant = Plant(params, PlantOptions(sync=False, hold_temperatures_c=60.0))
    s = plant.initial_state()
    s.v = 30.0
    for _ in range(100):
        s.v = 30.0
        s, sens = plant.step(s, PlantInputs(100.0, 0.0, float("nan"), 1e6, True, False), 0.01)
    assert s.m_rear == pytest.approx(sens.max_torque_rear, rel=1e-3)
    assert s.m_front == 0.0


def test_a_hot_magnet_gets_the_torque_of_the_current_limit(params):
    # 150 °C: phi = 0.87, so 305 A give 0.72 * 0.87 * 305 = 191.0 Nm; the plant clamps a
    # 210 Nm command there and counts the clamp, at 20 km/h (no field weakening)
    limit = 0.72 * 0.87 * 305.0
    for temp, expect in ((60.0, 210.0), (150.0, limit)):
        plant = Plant(params, PlantOptions(sync=False, hold_temperatures_c=temp))
        s = plant.initial_state()
        for _ in range(60):
            s.v = 20 / 3.6
            s, sens = plant.step(s, PlantInputs(100.0, 0.0, 210.0, 210.0, True, False), 0.01)
        assert sens.max_torque_rear == pytest.approx(expect, rel=1e-9) == sens.max_torque_front
        assert s.m_rear == pytest.approx(expect, rel=1e-3), temp
        assert (s.n_torque_clamped > 0) == (temp == 150.0)


def test_voltage_sags_under_load_and_soc_falls(params):
    plant = Plant(params, PlantOptions(sync=False, hold_temperatures_c=60.0))
    s = plant.initial_state()
    ocv = plant.battery.ocv(s.soc)
    s.v = 20.0
    s.m_front = s.m_rear = 150.0
    s1, sens = plant.step(s, PlantInputs(100.0, 0.0, 150.0, 150.0, True, False), 0.01)
    assert sens.v_dc == pytest.approx(ocv - params.battery.internal_resistance_ohm * sens.i_batt)
    assert sens.v_dc < ocv - 10 and s1.soc < s.soc
    assert sens.v_dc * sens.i_batt == pytest.approx(sens.p_el_front + sens.p_el_rear, rel=1e-9)


def test_the_car_stops_and_holds_instead_of_rolling_back(params):
    plant = Plant(params)
    s = plant.initial_state()
    s.v = 0.05
    for _ in range(200):
        s, _ = plant.step(s, PlantInputs(0.0, 0.0, 0.0, 0.0, True, False, 8.0), 0.01)  # uphill, no pedal
        assert s.v >= 0.0
    assert s.v == 0.0


def test_thermal_plant_heats_with_losses_and_fan_cools(params):
    plant = Plant(params)
    s = plant.initial_state()
    t0 = s.t_stat_r
    for _ in range(3000):  # 30 s hard at 80 km/h, rear only
        s.v = 80 / 3.6
        s, _ = plant.step(s, PlantInputs(100.0, 0.0, 0.0, 100.0, False, False), 0.01)
    assert s.t_stat_r > t0 + 3 and s.t_rot_r > t0 and s.t_cool > t0
    assert s.t_stat_r > s.t_stat_f  # the unused front motor stays cooler


def test_energy_balance_closes_on_a_segment(params):
    r = run_offline(get_cycle("ftp75").truncated(400), policy_factory("oracle"), params, PlantOptions())
    assert abs(r.metrics["energy_balance_residual_pct"]) < 1e-6
    assert abs(r.metrics["energy_balance_soc_residual_pct"]) < 0.01
    assert r.metrics["syncs"] > 0 and r.metrics["sync_kwh"] > 0


def test_a_run_stopped_before_its_first_step_reports_that_one_step(params):
    # SIGTERM to `opener run` before its first tick once gave an IndexError from the
    # empty rows; the run covers the one step it always drives
    stop = threading.Event()
    stop.set()
    r = run_offline(get_cycle("nedc"), policy_factory("fifty"), params, stop=stop)
    assert r.metrics["duration_s"] == pytest.approx(0.01) and r.metrics["distance_km"] == 0.0
    assert len(r.series["t"]) == 1
