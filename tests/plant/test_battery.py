"""OCV-R battery against hand-computed values."""

import math

import pytest

from vehicle_sim.plant.battery import Battery, interp


@pytest.fixture(scope="module")
def battery(params):
    return Battery(params.battery)


def test_ocv_is_cell_curve_times_cells(battery):
    assert battery.ocv(0.5) == pytest.approx(3.72 * 82)          # 305.04 V, the thesis's ~305 V
    assert battery.ocv(0.55) == pytest.approx(82 * (3.72 + 3.78) / 2)
    assert battery.ocv(1.2) == pytest.approx(4.15 * 82)          # clamped


def test_current_and_voltage_sag_for_a_power(battery):
    # P = 30 kW at 305.04 V OCV, R = 0.110 Ω: I = (OCV - sqrt(OCV² - 4RP)) / 2R
    ocv = 305.04
    i, sat = battery.current(ocv, 30000.0)
    assert not sat
    assert i == pytest.approx((305.04 - math.sqrt(305.04 ** 2 - 4 * 0.11 * 30000)) / 0.22)  # 102.1 A
    v = ocv - 0.11 * i
    assert v == pytest.approx(293.8, abs=0.05)
    assert v * i == pytest.approx(30000.0)
    i_chg, _ = battery.current(ocv, -30000.0)
    assert i_chg < 0 and ocv - 0.11 * i_chg > ocv  # charging raises the terminal voltage


def test_unreachable_power_saturates(battery):
    i, sat = battery.current(300.0, 1e6)
    assert sat and i == pytest.approx(300.0 / 0.22)


def test_limits_and_energy_content(battery):
    assert battery.discharge_limit(0.5) == pytest.approx(120000.0)
    assert battery.charge_limit(0.95) == pytest.approx(10000.0)
    assert battery.charge_limit(0.85) == pytest.approx(47500.0)
    assert battery.nominal_energy_wh() == pytest.approx(40000, rel=0.01)  # thesis: 40 kWh
    # energy between two SOCs from the exact integral of the piecewise-linear OCV
    e = battery.energy_between(0.5, 0.6)
    assert e == pytest.approx(0.1 * 131 * 3600 * 82 * (3.72 + 3.78) / 2)
    assert battery.energy_between(0.6, 0.5) == pytest.approx(-e)


def test_interp_clamps():
    assert interp(-1, (0, 1), (5, 7)) == 5
    assert interp(0.25, (0, 1), (5, 7)) == 5.5
    assert interp(3, (0, 1), (5, 7)) == 7
