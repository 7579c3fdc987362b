"""Front dog clutch: state sequence, timing, spin-down and synchronisation energy."""

import pytest

from vehicle_sim.plant.model import Clutch, Plant, PlantInputs, PlantOptions

DT = 0.01
V = 50 / 3.6


def cruise(plant, s, close, n, m_front=20.0, sync_request=False):
    """n steps at constant speed (held), front torque command m_front; returns states and sensors."""
    out = []
    for _ in range(n):
        s.v = V
        s, sens = plant.step(s, PlantInputs(10.0, 0.0, m_front, 20.0, close, sync_request), DT)
        out.append((s, sens))
    return s, out


@pytest.fixture
def plant(params):
    return Plant(params, PlantOptions(sync=True, hold_temperatures_c=60.0))


def test_open_spin_down_sync_engage_sequence(plant, params):
    s = plant.initial_state()
    s.v = V
    s.w_front = plant.lon.motor_speed(V)
    s, warm = cruise(plant, s, True, 20)
    assert s.clutch == Clutch.CLOSED and s.m_front > 19.0

    # open: torque to zero while the dog teeth travel (0.1 s), then open
    s, opening = cruise(plant, s, False, 12)
    states = [st.clutch for st, _ in opening]
    assert states[:10] == [Clutch.DISENGAGING] * 10 and states[10] == Clutch.OPEN  # 0.1 s
    assert opening[-1][0].m_front == 0.0

    # open: no power drawn, the rotor spins down by its own drag
    s, spin = cruise(plant, s, False, 300)
    w = [st.w_front for st, _ in spin]
    assert all(b <= a for a, b in zip(w, w[1:])) and w[-1] < w[0] - 20
    assert all(sens.p_el_front == 0.0 for _, sens in spin)
    assert all(st.m_front == 0.0 for st, _ in spin)

    # close: synchronise to the rear speed, settle, engage (0.35 s), closed
    e0 = s.e_sync
    s, closing = cruise(plant, s, True, 150)
    seq = [st.clutch for st, _ in closing]
    i_eng = seq.index(Clutch.ENGAGING)
    i_closed = seq.index(Clutch.CLOSED)
    assert set(seq[:i_eng]) == {Clutch.SYNCHRONISING}
    assert (i_closed - i_eng) * DT == pytest.approx(params.clutch.engage_time_s, abs=DT)
    assert all(st.m_front == 0.0 for st, _ in closing[:i_closed])  # no torque before the teeth are in
    assert abs(closing[i_eng][0].w_front - plant.lon.motor_speed(V)) < params.clutch.sync_tolerance_rad_s + 1
    assert s.e_sync > e0  # synchronising costs battery energy
    assert closing[-1][0].m_front > 19.0
    assert s.n_syncs == 1


def test_sync_from_standstill_rotor_takes_about_half_a_second_or_more(plant, params):
    s = plant.initial_state()
    s.v = V
    s.clutch = int(Clutch.OPEN)
    s.w_front = 0.0
    s, closing = cruise(plant, s, True, 200)
    i_closed = [st.clutch for st, _ in closing].index(Clutch.CLOSED)
    t = (i_closed + 1) * DT
    # spin-up of J = rotor + gear to 362 rad/s at <= 35 Nm, settle 0.1 s, then 0.35 s of travel
    j = params.pmsm.rotor_inertia_kgm2 + params.driveline.gear_inertia_kgm2
    c = params.clutch
    t_min = j * plant.lon.motor_speed(V) / c.sync_torque_nm + c.sync_settle_time_s + c.engage_time_s
    assert t_min - 0.05 <= t <= t_min + 0.3
    assert 0.5 < t < 1.5
    # the energy drawn is at least the rotor's kinetic energy at axle speed
    assert s.e_sync >= 0.5 * j * plant.lon.motor_speed(V) ** 2


def test_sync_request_without_close_holds_speed_but_not_teeth(plant):
    s = plant.initial_state()
    s.v = V
    s.clutch = int(Clutch.OPEN)
    s.w_front = 100.0
    s, out = cruise(plant, s, False, 100, sync_request=True)
    assert s.clutch == Clutch.SYNCHRONISING
    assert abs(s.w_front - plant.lon.motor_speed(V)) < 8.0


def test_ideal_clutch_switches_instantly_and_costs_nothing(params):
    plant = Plant(params, PlantOptions(sync=False, hold_temperatures_c=60.0))
    s = plant.initial_state()
    s.v = V
    s, out = cruise(plant, s, False, 5)
    assert out[0][0].clutch == Clutch.OPEN
    s, out = cruise(plant, s, True, 5)
    assert out[0][0].clutch == Clutch.CLOSED and s.e_sync == 0.0
