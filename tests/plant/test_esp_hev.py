"""ESP-hev blending (fig. 2.7): shares at 0.5 / 2 / 4 m/s², limits, and the friction make-up."""

import pytest

from vehicle_sim.plant.esp_hev import EspHev
from vehicle_sim.plant.model import Plant, PlantInputs, PlantOptions


@pytest.fixture(scope="module")
def esp(params):
    return EspHev(params.esp_hev)


@pytest.mark.parametrize("a_req, share", [(0.5, 1.0), (1.0, 1.0), (2.0, 0.25), (3.0, 0.0), (4.0, 0.0)])
def test_recuperation_share(esp, a_req, share):
    # full up to 1 m/s², falling linearly to none at 3 m/s²: at 2 m/s² 0.5 of 2 m/s² = 25 %
    assert esp.regen_share_decel(a_req) / a_req == pytest.approx(share)


def test_pedal_to_deceleration_and_fade(esp):
    assert esp.requested_decel(20.0) == pytest.approx(2.0)   # 100 % pedal = 10 m/s²
    assert esp.requested_decel(150.0) == pytest.approx(10.0)
    assert esp.fade(30 / 3.6) == 1.0
    assert esp.fade(14 / 3.6) == pytest.approx(0.5)          # band 8-20 km/h
    assert esp.fade(5 / 3.6) == 0.0


def test_request_limited_by_generator_and_battery(esp):
    kw = dict(v=15.0, mass=2000.0, wheel_radius=0.3, ratio=8.0, eta_pt=0.9, omega_motor=400.0)
    free = esp.regen_request(0.5, gen_torque_limit=1e9, charge_limit_w=1e9, **kw)
    assert free == pytest.approx(-2000 * 0.5 * 0.3 * 0.9 / 8.0)  # -33.75 Nm at the motor shaft
    assert esp.regen_request(0.5, gen_torque_limit=20.0, charge_limit_w=1e9, **kw) == pytest.approx(-20.0)
    assert esp.regen_request(0.5, gen_torque_limit=1e9, charge_limit_w=4000.0, **kw) == pytest.approx(-10.0)
    assert esp.regen_request(4.0, gen_torque_limit=1e9, charge_limit_w=1e9, **kw) == 0.0


@pytest.mark.parametrize("a_req", [0.5, 2.0, 4.0])
def test_plant_blends_friction_for_the_rest(params, a_req):
    """Braking at 60 km/h with the rear motor taking the ESP request: motor + friction = request."""
    plant = Plant(params, PlantOptions(sync=True, hold_temperatures_c=60.0))
    s = plant.initial_state()
    s.v = 60 / 3.6
    pedal = a_req * 10.0
    _, regen = plant.esp_request(s, pedal)
    for _ in range(30):  # let the torque lag settle
        s.v = 60 / 3.6
        s, sens = plant.step(s, PlantInputs(0.0, pedal, 0.0, regen, True, False), 0.01)
    f_req = params.vehicle.mass_kg * a_req
    f_motor = -plant.lon.wheel_force(sens.m_rear)
    share = f_motor / f_req
    expected = {0.5: 1.0, 2.0: 0.25, 4.0: 0.0}[a_req]
    assert share == pytest.approx(expected, abs=0.01)
    assert sens.friction_force_n == pytest.approx(f_req - f_motor, rel=1e-6)
