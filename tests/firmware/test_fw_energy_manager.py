"""The ECU step: determinism, the pedal map, protection limits under random inputs."""

import ast
import math
import pathlib

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_py.core.calibration import load_calibration
from firmware_py.core.energy_manager import EnergyManager, pedal_fraction
from firmware_py.core.limits import allocate, envelope_torque
from firmware_py.core.signals import ClutchState, Inputs

CAL = load_calibration()
FW = pathlib.Path(__file__).resolve().parents[2] / "firmware_py"


def test_firmware_never_imports_the_plant_or_a_clock():
    for f in FW.rglob("*.py"):
        tree = ast.parse(f.read_text())
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
                assert not any(n.split(".")[0] == "vehicle_sim" for n in names), f
        if f.name not in ("__main__.py", "runtime.py"):   # the process shell owns the clock
            src = f.read_text()
            for clock in ("time.time(", "time.monotonic(", "time.perf_counter(", "time.sleep("):
                assert clock not in src, (f, clock)


def trace(n=3000):
    """A synthetic drive: launch, cruise, brake, with the clutch following the commands."""
    out = []
    for k in range(n):
        t = k * 0.01
        accel = 40.0 if t < 10 else (10.0 if t < 20 else 0.0)
        brake = 20.0 if t >= 20 else 0.0
        v = min(t, 10) * 5 if t < 20 else max(50 - (t - 20) * 5, 0)
        n_r = v / 3.6 / 0.32 * 8.52 * 30 / math.pi
        out.append(Inputs(accel_pedal_pct=accel, brake_pedal_pct=brake, vehicle_speed_kmh=v,
                          front_speed_rpm=n_r, rear_speed_rpm=n_r, front_torque_nm=30.0, rear_torque_nm=40.0,
                          regen_request_nm=-40.0 if brake else 0.0, clutch_state=int(ClutchState.CLOSED)))
    return out


@pytest.mark.parametrize("strategy", ["BM1", "BM2", "BM5", "BM9", "BM13", "BM13T"])
def test_same_inputs_same_outputs_bit_for_bit(strategy):
    inputs = trace()
    a, b = EnergyManager(CAL, strategy), EnergyManager(CAL, strategy)
    out_a = [a.step(i, k * 0.01) for k, i in enumerate(inputs)]
    out_b = [b.step(i, k * 0.01) for k, i in enumerate(inputs)]
    assert out_a == out_b
    a.reset()
    assert [a.step(i, k * 0.01) for k, i in enumerate(inputs)] == out_a  # reset = a fresh ECU


def test_pedal_map():
    x, y = CAL.ecu.pedal.pedal_pct, CAL.ecu.pedal.torque_fraction
    assert pedal_fraction(x, y, 0.0) == 0.0 and pedal_fraction(x, y, 2.0) == 0.0   # dead band
    assert pedal_fraction(x, y, 51.0) == pytest.approx(0.5)
    assert pedal_fraction(x, y, 100.0) == 1.0 and pedal_fraction(x, y, 150.0) == 1.0
    em = EnergyManager(CAL, "BM5")
    out = em.step(Inputs(accel_pedal_pct=100.0, rear_speed_rpm=1000.0, front_speed_rpm=1000.0), 0.0)
    assert out.torque_demand_nm == pytest.approx(2 * 210.0)
    assert out.torque_cmd_front_nm == pytest.approx(210.0) and out.torque_cmd_rear_nm == pytest.approx(210.0)


def test_brake_overrides_accelerator_and_uses_the_esp_request():
    em = EnergyManager(CAL, "BM5")
    out = em.step(Inputs(accel_pedal_pct=60.0, brake_pedal_pct=10.0, regen_request_nm=-35.0,
                         rear_speed_rpm=3000.0, front_speed_rpm=3000.0), 0.0)
    assert out.torque_demand_nm == -35.0
    assert out.torque_cmd_front_nm == 0.0 and out.torque_cmd_rear_nm == -35.0  # rear recuperates alone (ch. 3)


def test_rear_carries_the_demand_while_the_front_synchronises():
    em = EnergyManager(CAL, "BM2")
    out = em.step(Inputs(accel_pedal_pct=60.0, rear_speed_rpm=2000.0, front_speed_rpm=500.0,
                         clutch_state=int(ClutchState.SYNCHRONISING)), 0.0)
    assert out.front_clutch_close and out.sync_request
    assert out.torque_cmd_front_nm == 0.0
    assert out.torque_cmd_rear_nm == pytest.approx(min(out.torque_demand_nm, 210.0))


def test_derating_above_the_stator_limit():
    em = EnergyManager(CAL, "BM5")
    out = em.step(Inputs(accel_pedal_pct=100.0, rear_speed_rpm=1000.0, front_speed_rpm=1000.0,
                         front_stator_c=152.5, rear_stator_c=60.0), 0.0)
    assert out.derate_front == pytest.approx(0.5)
    assert out.torque_cmd_front_nm == pytest.approx(105.0) and out.torque_cmd_rear_nm == pytest.approx(210.0)


def test_no_traction_on_an_empty_battery():
    em = EnergyManager(CAL, "BM13")
    out = em.step(Inputs(accel_pedal_pct=80.0, rear_speed_rpm=3000.0, front_speed_rpm=3000.0, discharge_limit_kw=0.0), 0.0)
    assert out.torque_cmd_front_nm == 0.0 and out.torque_cmd_rear_nm == 0.0


inputs_strategy = st.builds(
    Inputs,
    accel_pedal_pct=st.floats(-10, 150), brake_pedal_pct=st.one_of(st.just(0.0), st.floats(0, 100)),
    front_speed_rpm=st.floats(0, 11000), rear_speed_rpm=st.floats(0, 11000),
    front_stator_c=st.floats(-40, 200), rear_stator_c=st.floats(-40, 200),
    battery_voltage_v=st.floats(200, 360), discharge_limit_kw=st.floats(0, 150), charge_limit_kw=st.floats(0, 80),
    regen_request_nm=st.floats(-500, 0), clutch_state=st.sampled_from([int(c) for c in ClutchState]),
)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(inp=inputs_strategy, strategy=st.sampled_from(["BM1", "BM2", "BM3", "BM4", "BM5", "BM13"]))
def test_protection_limits_hold_for_any_input(inp, strategy):
    em = EnergyManager(CAL, strategy)
    out = em.step(inp, 0.0)
    env = envelope_torque(CAL.motor_map.envelope, inp.rear_speed_rpm, inp.battery_voltage_v)
    lim_f, lim_r = env * out.derate_front, env * out.derate_rear
    eps = 1e-6
    assert abs(out.torque_cmd_front_nm) <= lim_f + eps and abs(out.torque_cmd_rear_nm) <= lim_r + eps
    total = out.torque_cmd_front_nm + out.torque_cmd_rear_nm
    w = inp.rear_speed_rpm * math.pi / 30
    if w > 1.0:
        assert total * w <= inp.discharge_limit_kw * 1000 * 0.95 * 0.90 + 1e-3
        assert -total * w <= inp.charge_limit_kw * 1000 * 0.95 + 1e-3
    if inp.brake_pedal_pct > 0:
        assert out.torque_cmd_front_nm <= eps and out.torque_cmd_rear_nm <= eps   # never drive against the brake
        assert out.torque_cmd_front_nm == 0.0                                    # rear-only recuperation
    if inp.clutch_state != ClutchState.CLOSED:
        assert out.torque_cmd_front_nm == 0.0
    # the commands sum to the demand whenever the limits allow
    if abs(out.torque_demand_nm) <= (lim_r + (lim_f if inp.clutch_state == ClutchState.CLOSED and out.torque_demand_nm > 0 else 0.0)) - eps:
        assert total == pytest.approx(out.torque_demand_nm, abs=1e-6)
    assert all(math.isfinite(x) for x in (out.torque_cmd_front_nm, out.torque_cmd_rear_nm, out.u_f))


@given(demand=st.floats(-800, 800), u=st.floats(0, 1), lf=st.floats(0, 300), lr=st.floats(0, 300))
def test_allocate_never_exceeds_a_limit_and_meets_feasible_demand(demand, u, lf, lr):
    mf, mr = allocate(demand, u, lf, lr)
    assert abs(mf) <= lf + 1e-9 and abs(mr) <= lr + 1e-9
    if abs(demand) <= lf + lr - 1e-9:
        assert mf + mr == pytest.approx(demand, abs=1e-9)
    assert (mf + mr) * demand >= 0 or demand == 0
