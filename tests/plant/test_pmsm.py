"""PMSM envelope (fig. 2.5) and loss model against hand-computed values."""


import pytest

from dbc.units import RPM
from vehicle_sim.plant.pmsm import PMSM


@pytest.fixture(scope="module")
def motor(params):
    return PMSM(params.pmsm)


def test_envelope_corners(motor):
    # constant torque below the corner speed 50 kW / 210 Nm = 238.1 rad/s, constant power above
    assert motor.corner_speed(305.0) == pytest.approx(50000 / 210)
    assert motor.max_torque(100.0, 305.0) == pytest.approx(210.0)
    assert motor.max_torque(50000 / 210, 305.0) == pytest.approx(210.0)
    assert motor.max_torque(500.0, 305.0) == pytest.approx(100.0)
    assert motor.max_torque(500.0, 305.0) * 500.0 == pytest.approx(50000.0)
    # the taper from 9600 rpm brings it to zero at 10 000 rpm
    assert motor.max_torque(10000 * RPM, 305.0) == 0.0
    w = 9800 * RPM
    assert motor.max_torque(w, 305.0) == pytest.approx(50000 / w * 0.5)
    assert motor.max_torque(-500.0, 305.0) == motor.max_torque(500.0, 305.0)


def test_envelope_depends_on_dc_voltage(motor):
    # below the nominal 305 V the inverter's voltage limit caps the power proportionally
    assert motor.max_torque(500.0, 244.0) == pytest.approx(80.0)
    assert motor.corner_speed(244.0) == pytest.approx(40000 / 210)
    assert motor.max_torque(500.0, 350.0) == pytest.approx(100.0)  # capped at the rating above V_nom


def test_copper_loss_temperature_coefficients(motor):
    # stator: copper +0.393 %/K
    cu20 = motor.losses(100.0, 100.0, 20.0, 20.0, 305.0)[0]
    cu80 = motor.losses(100.0, 100.0, 80.0, 20.0, 305.0)[0]
    assert cu80 / cu20 == pytest.approx(1 + 0.00393 * 60)
    # rotor: remanence -0.1 %/K -> 1/phi more current -> 1/phi² copper (no field weakening at low speed)
    cu_hot_rotor = motor.losses(100.0, 100.0, 20.0, 120.0, 305.0)[0]
    assert cu_hot_rotor / cu20 == pytest.approx(1 / 0.9 ** 2)
    # and the copper loss is 3 R I² with I = M / k_t
    r = motor.p.phase_resistance_ohm
    assert cu20 == pytest.approx(3 * r * (100.0 / motor.p.torque_constant_nm_per_a) ** 2)


def test_efficiency_eq_3_2_and_3_3(motor):
    w, m = 400.0, 80.0
    loss = motor.loss(m, w, 60, 60, 305)
    assert motor.efficiency(m, w, 60, 60, 305) == pytest.approx(m * w / (m * w + loss))
    gl = motor.loss(-m, w, 60, 60, 305)
    assert motor.efficiency(-m, w, 60, 60, 305) == pytest.approx((-m * w + gl) / (-m * w))
    assert motor.electric_power(-m, w, 60, 60, 305) < 0  # recuperating
    peak = max(motor.efficiency(q, rpm * RPM, 60, 60, 305)
               for rpm in range(500, 9500, 250) for q in range(10, 211, 10)
               if q <= motor.max_torque(rpm * RPM, 305))
    assert 0.93 < peak < 0.975


def test_hotter_motor_is_less_efficient(motor):
    cold = motor.efficiency(60.0, 500.0, 40.0, 40.0, 305.0)
    assert motor.efficiency(60.0, 500.0, 120.0, 40.0, 305.0) < cold
    assert motor.efficiency(60.0, 500.0, 40.0, 120.0, 305.0) < cold


def test_zero_torque_drag_and_decoupled_drag(motor):
    w = 120 / 3.6 / 0.32 * 8.52  # 120 km/h
    drag = motor.loss(0.0, w, 60, 60, 305)
    assert 1000 < drag < 3000  # energised at zero torque: iron, mechanical, field weakening, inverter
    iron, mech = motor.drag_losses(w, 60)
    assert iron + mech < drag  # de-energised it pays no copper or inverter losses
    assert motor.drag_torque(w, 60) == pytest.approx((iron + mech) / w)
    assert motor.loss(0.0, 0.0, 60, 60, 305) == pytest.approx(motor.p.inverter_standby_w)
