"""PMSM envelope (fig. 2.5) and loss model against hand-computed values."""


import dataclasses
import math

import pytest

from dbc.common.units import RPM
from vehicle_sim.plant.pmsm import PMSM


@pytest.fixture(scope="module")
def motor(params):
    return PMSM(params.pmsm)


def test_envelope_corners(motor):
    # constant torque below the corner speed 50 kW / 210 Nm = 238.1 rad/s, constant power above
    assert motor.corner_speed(305.0) == pytest.approx(50000 / 210)
    assert motor.max_torque(100.0, 305.0, 20.0) == pytest.approx(210.0)
    assert motor.max_torque(50000 / 210, 305.0, 20.0) == pytest.approx(210.0)
    assert motor.max_torque(500.0, 305.0, 20.0) == pytest.approx(100.0)
    assert motor.max_torque(500.0, 305.0, 20.0) * 500.0 == pytest.approx(50000.0)
    # the taper from 9600 rpm brings it to zero at 10 000 rpm
    assert motor.max_torque(10000 * RPM, 305.0, 20.0) == 0.0
    w = 9800 * RPM
    assert motor.max_torque(w, 305.0, 20.0) == pytest.approx(50000 / w * 0.5)
    assert motor.max_torque(-500.0, 305.0, 20.0) == motor.max_torque(500.0, 305.0, 20.0)


def test_envelope_depends_on_dc_voltage(motor):
    # below the nominal 305 V the inverter's voltage limit caps the power proportionally
    assert motor.max_torque(500.0, 244.0, 20.0) == pytest.approx(80.0)
    assert motor.corner_speed(244.0) == pytest.approx(40000 / 210)
    assert motor.max_torque(500.0, 350.0, 20.0) == pytest.approx(100.0)  # capped at the rating above V_nom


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
               if q <= motor.max_torque(rpm * RPM, 305, 20.0))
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


def test_iron_loss_follows_the_d_axis_flux(motor):
    p = motor.p
    kh, ke = p.hysteresis_loss_w_per_rad_s, p.eddy_loss_w_per_rad2_s2
    # below field weakening the air-gap flux is the magnet's: P_fe ~ phi²
    w = 200.0
    cold, hot = motor.losses(0.0, w, 20, 20, 305)[1], motor.losses(0.0, w, 20, 120, 305)[1]
    assert cold == pytest.approx(kh * w + ke * w * w)
    assert hot == pytest.approx((kh * w + ke * w * w) * 0.9 ** 2)
    # above w_fw = 430 rad/s (zero torque, 305 V, 20 °C) w psi_d is held at the voltage limit:
    # psi_d / psi_m0 = 430 / w, and I_d = I_ch (1 - 430 / w)
    w = 600.0
    r = 430.0 / 600.0
    assert motor.losses(0.0, w, 20, 20, 305)[1] == pytest.approx((kh * w + ke * w * w) * r * r)
    # a hotter magnet starts weakening later (w_fw = 430 / phi) but the flux the voltage allows
    # is the same, so the iron loss is too; it needs less I_d for it: I_ch phi (1 - w_fw / w)
    assert motor.losses(0.0, w, 20, 120, 305)[1] == pytest.approx(motor.losses(0.0, w, 20, 20, 305)[1])
    r3 = 3 * p.phase_resistance_ohm
    id_cold = p.fw_characteristic_current_a * (1 - 430.0 / 600.0)
    id_hot = p.fw_characteristic_current_a * 0.9 * (1 - 430.0 / 0.9 / 600.0)
    assert motor.losses(0.0, w, 20, 20, 305)[0] == pytest.approx(r3 * id_cold ** 2)
    assert motor.losses(0.0, w, 20, 120, 305)[0] == pytest.approx(r3 * id_hot ** 2)
    # with torque, field weakening starts at 430 (1 - 0.43 M / 210): at 84 Nm, 354.8 rad/s
    m = 84.0
    w_fw = 430.0 * (1 - 0.43 * m / 210.0)
    assert motor.losses(m, w, 20, 20, 305)[1] == pytest.approx((kh * w + ke * w * w) * (w_fw / w) ** 2)
    # the de-energised rotor has no I_d: its iron loss keeps the magnet's flux
    assert motor.drag_losses(w, 20)[0] == pytest.approx(kh * w + ke * w * w)


def test_loss_array_matches_losses_across_field_weakening(motor):
    import numpy as np
    for m, w, t in ((0.0, 600.0, 120.0), (84.0, 600.0, 20.0), (150.0, 300.0, 80.0), (30.0, 100.0, 60.0), (-60.0, -700.0, 40.0)):
        got = float(motor.loss_array(np.array([m]), np.array([w]), 60.0, t, 305.0)[0])
        assert got == pytest.approx(motor.loss(m, w, 60.0, t, 305.0), rel=1e-12)


def test_current_limit_lowers_the_peak_torque_of_a_hot_magnet(motor):
    kt, imax = motor.p.torque_constant_nm_per_a, motor.p.inverter_current_limit_a
    # 20 °C: k_t I_max = 219.6 Nm > 210 Nm, the envelope holds
    assert motor.max_torque(100.0, 305.0, 20.0) == pytest.approx(210.0)
    # up to the magnet temperature where k_t phi I_max = 210 Nm
    t_edge = 20.0 + (210.0 / (kt * imax) - 1.0) / motor.p.remanence_coeff_per_k
    assert 60.0 < t_edge < 70.0
    assert motor.max_torque(100.0, 305.0, t_edge - 0.5) == pytest.approx(210.0)
    # above it, no field weakening at 100 rad/s: M = k_t phi I_max
    assert motor.max_torque(100.0, 305.0, 100.0) == pytest.approx(kt * 0.92 * imax)
    assert motor.max_torque(100.0, 305.0, 150.0) == pytest.approx(kt * 0.87 * imax)
    assert motor.max_torque(-100.0, 305.0, 150.0) == motor.max_torque(100.0, 305.0, 150.0)
    # at that torque the copper loss is 3 R I_max² (worked out by losses(), not max_torque())
    m = motor.max_torque(100.0, 305.0, 150.0)
    assert motor.losses(m, 100.0, 20.0, 150.0, 305.0)[0] == pytest.approx(3 * motor.p.phase_resistance_ohm * imax ** 2)


def test_current_limit_in_field_weakening(params):
    # a 120 A inverter: at 600 rad/s the envelope's 83.3 Nm needs 131 A, and the limit sits
    # where I_q and I_d together reach 120 A
    small = PMSM(dataclasses.replace(params.pmsm, inverter_current_limit_a=120.0))
    w = 600.0
    m = small.max_torque(w, 305.0, 20.0)
    assert 0.0 < m < 50000.0 / w
    iq = m / 0.72
    id_ = 150.0 * (1 - 430.0 * (1 - 0.43 * m / 210.0) / w)
    assert math.hypot(iq, id_) == pytest.approx(120.0)
    r3 = 3 * params.pmsm.phase_resistance_ohm
    assert small.losses(m, w, 20.0, 20.0, 305.0)[0] == pytest.approx(r3 * 120.0 ** 2)
    # at 1000 rad/s holding the speed alone would take 150 (1 - 0.43) = 85.5 A: a 60 A inverter cannot
    tiny = PMSM(dataclasses.replace(params.pmsm, inverter_current_limit_a=60.0, max_speed_rpm=12000.0, taper_start_rpm=11000.0))
    assert tiny.max_torque(1000.0, 305.0, 20.0) == 0.0
