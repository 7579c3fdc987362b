"""Forces of eq. 2.1-2.7 against hand-computed values (round numbers, not the prototype)."""

import math

import pytest

from vehicle_sim.plant.longitudinal import Longitudinal
from vehicle_sim.plant.parameters import DrivelineParams, PMSMParams, VehicleParams, load_params


@pytest.fixture
def lon():
    v = VehicleParams(mass_kg=1000.0, drag_coefficient=0.3, frontal_area_m2=2.0, rolling_resistance=0.01,
                      wheel_radius_m=0.3, wheel_inertia_kgm2=0.9, air_density_kgm3=1.2, gravity_ms2=10.0)
    d = DrivelineParams(i_tr=4.0, i_df=2.0, eta_tr=0.9, eta_df=1.0, gear_inertia_kgm2=0.0, torque_time_constant_s=0.02)
    m = load_params().pmsm
    m = PMSMParams(**{**m.__dict__, "rotor_inertia_kgm2": 0.05})
    return Longitudinal(v, d, m)


def test_aero_drag_eq_2_2(lon):
    # 1/2 * 1.2 * 0.3 * 2.0 * 10² = 36 N; headwind adds to the airspeed, tailwind subtracts.
    assert lon.aero(10.0) == pytest.approx(36.0)
    assert lon.aero(10.0, wind=5.0) == pytest.approx(0.36 * 225)
    assert lon.aero(10.0, wind=-10.0) == pytest.approx(0.0)


def test_rolling_and_grade_eq_2_1_2_3(lon):
    roll, grade = lon.grade_forces(0.0)
    assert roll == pytest.approx(100.0) and grade == pytest.approx(0.0)
    roll, grade = lon.grade_forces(10.0)  # 10 %: phi = atan(0.1)
    assert grade == pytest.approx(10000.0 * 0.1 / math.sqrt(1.01))  # 995.04 N
    assert roll == pytest.approx(100.0 / math.sqrt(1.01))           # 99.50 N
    _, down = lon.grade_forces(-10.0)
    assert down == pytest.approx(-grade)


def test_wheel_force_eq_2_7_both_directions(lon):
    # traction: 100 Nm * 8 * 0.9 / 0.3 m = 2400 N; recuperation: the gear loses on the way back
    assert lon.wheel_force(100.0) == pytest.approx(2400.0)
    assert lon.wheel_force(-100.0) == pytest.approx(-100.0 * 8 / (0.9 * 0.3))
    assert lon.motor_speed(15.0) == pytest.approx(400.0)  # 15 m/s / 0.3 m * 8


def test_equivalent_mass_counts_coupled_rotors(lon):
    wheels = 4 * 0.9 / 0.09                     # 40 kg
    rotor = 0.05 * (8 / 0.3) ** 2               # 35.56 kg per coupled motor
    assert lon.equivalent_mass(False) == pytest.approx(1000 + wheels + rotor)
    assert lon.equivalent_mass(True) == pytest.approx(1000 + wheels + 2 * rotor)
