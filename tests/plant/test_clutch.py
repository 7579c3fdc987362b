"""Front dog clutch: state sequence, timing, spin-down and synchronisation energy."""

import itertools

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
    s, _warm = cruise(plant, s, True, 20)
    assert s.clutch == Clutch.CLOSED and s.m_front > 19.0

    # open: torque to zero while the dog teeth travel (0.1 s), then open
    s, opening = cruise(plant, s, False, 12)
    states = [st.clutch for st, _ in opening]
    assert states[:10] == [Clutch.DISENGAGING] * 10 and states[10] == Clutch.OPEN  # 0.1 s
    assert opening[-1][0].m_front == 0.0

    # open: no power drawn, the rotor spins down by its own drag
    s, spin = cruise(plant, s, False, 300)
    w = [st.w_front for st, _ in spin]
    assert all(b <= a for a, b in itertools.pairwise(w)) and w[-1] < w[0] - 20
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
    s, _out = cruise(plant, s, False, 100, sync_request=True)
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


# -- the pure clutch functions, by hand ------------------------------------------------

from vehicle_sim.plant.clutch import free_rotor, transition  # noqa: E402
from vehicle_sim.plant.parameters import ClutchParams  # noqa: E402
from vehicle_sim.plant.pmsm import PMSM  # noqa: E402

# Binary fractions, so that every timer below is exact and the step counts are plain arithmetic.
QP = ClutchParams(sync_torque_nm=35.0, sync_speed_gain_per_s=2.0, sync_tolerance_rad_s=8.0,
                  sync_settle_time_s=0.5, engage_time_s=0.75, disengage_time_s=0.5)
QDT = 0.25


def drive(clutch, timer, close, n, slip=0.0, sync_request=False, p=QP, dt=QDT):
    """n calls of transition with a fixed slip; the (clutch, timer, torque_ok, coupled, started) of each."""
    out = []
    for _ in range(n):
        clutch, timer, ok, coupled, started = transition(clutch, timer, close, sync_request, 300.0, 300.0 - slip, p, True, dt)
        out.append((clutch, timer, ok, coupled, started))
    return out


def test_transition_open_to_closed_timing():
    seq = drive(Clutch.OPEN, 0.0, True, 7, slip=3.0)
    # step 1: a close request starts a synchronisation
    assert seq[0] == (Clutch.SYNCHRONISING, 0.0, False, False, True)
    # steps 2-3: slip inside the tolerance for settle = 0.5 s = 2 steps, then the teeth move
    assert seq[1] == (Clutch.SYNCHRONISING, 0.25, False, False, False)
    assert seq[2] == (Clutch.ENGAGING, 0.75, False, False, False)
    # steps 4-6: engage = 0.75 s = 3 steps of travel; torque only once closed at the start of a step
    assert seq[3] == (Clutch.ENGAGING, 0.5, False, False, False)
    assert seq[4] == (Clutch.ENGAGING, 0.25, False, False, False)
    assert seq[5] == (Clutch.CLOSED, 0.0, False, False, False)
    assert seq[6] == (Clutch.CLOSED, 0.0, True, True, False)
    assert sum(started for *_, started in seq) == 1


def test_transition_closed_to_open_timing():
    seq = drive(Clutch.CLOSED, 0.0, False, 4)
    # the teeth stay in (coupled) while they travel out, but no torque is allowed
    assert seq[0] == (Clutch.DISENGAGING, 0.5, False, True, False)
    assert seq[1] == (Clutch.DISENGAGING, 0.25, False, True, False)
    assert seq[2] == (Clutch.OPEN, 0.0, False, True, False)
    assert seq[3] == (Clutch.OPEN, 0.0, False, False, False)


def test_transition_settle_timer_restarts_when_slip_leaves_tolerance():
    c, t, *_ = drive(Clutch.SYNCHRONISING, 0.0, True, 1, slip=3.0)[-1]
    assert (c, t) == (Clutch.SYNCHRONISING, 0.25)
    c, t, *_ = drive(c, t, True, 1, slip=8.0)[-1]  # at the tolerance: outside
    assert (c, t) == (Clutch.SYNCHRONISING, 0.0)
    c, t, *_ = drive(c, t, True, 1, slip=-7.5)[-1]  # either sign of slip counts
    assert (c, t) == (Clutch.SYNCHRONISING, 0.25)


def test_transition_sync_request_holds_speed_without_engaging_and_withdrawals():
    seq = drive(Clutch.OPEN, 0.0, False, 10, slip=0.0, sync_request=True)
    assert seq[0][0] == Clutch.SYNCHRONISING and seq[0][4]
    assert all(c == Clutch.SYNCHRONISING for c, *_ in seq)  # settled long ago, but no close request
    assert drive(Clutch.SYNCHRONISING, 1.0, False, 1)[0][:2] == (Clutch.OPEN, 0.0)
    assert drive(Clutch.ENGAGING, 0.5, False, 1)[0][0] == Clutch.OPEN
    # a close while the teeth travel out puts them straight back
    assert drive(Clutch.DISENGAGING, 0.25, True, 1)[0][:3] == (Clutch.CLOSED, 0.25, False)


def test_transition_at_the_rig_step_matches_the_parameters(params):
    p, dt = params.clutch, 0.01
    seq = drive(Clutch.OPEN, 0.0, True, 100, slip=0.0, p=p, dt=dt)
    states = [c for c, *_ in seq]
    n_settle, n_engage = round(p.sync_settle_time_s / dt), round(p.engage_time_s / dt)
    # index 0 starts the synchronisation; each later step adds dt to the settle timer or takes it off the travel
    assert states.index(Clutch.ENGAGING) == n_settle
    assert states.index(Clutch.CLOSED) == n_settle + n_engage
    seq = drive(Clutch.CLOSED, 0.0, False, 100, p=p, dt=dt)
    assert [c for c, *_ in seq].index(Clutch.OPEN) == round(p.disengage_time_s / dt)


def test_transition_ideal_clutch_switches_at_once_and_always_couples():
    for clutch in Clutch:
        assert transition(clutch, 0.3, True, False, 300.0, 0.0, QP, False, QDT) == (Clutch.CLOSED, 0.3, True, True, False)
        assert transition(clutch, 0.3, False, True, 300.0, 0.0, QP, False, QDT) == (Clutch.OPEN, 0.3, False, True, False)


def _drag(params, w, t_rot):
    m = params.pmsm
    phi = 1.0 + m.remanence_coeff_per_k * (t_rot - 20.0)
    return ((m.hysteresis_loss_w_per_rad_s + m.eddy_loss_w_per_rad2_s2 * w) * phi * phi
            + m.friction_loss_w_per_rad_s + m.windage_loss_w_per_rad3_s3 * w * w)


def test_free_rotor_spins_down_on_its_drag(params):
    mot, p, dt = PMSM(params.pmsm), params.clutch, 0.01
    j = params.pmsm.rotor_inertia_kgm2 + params.driveline.gear_inertia_kgm2
    w0 = 300.0
    drag = _drag(params, w0, 60.0)  # (0.6 + 1e-4 * 300) 0.96² + 0.08 + 2e-7 * 300² = 0.679 Nm at 60 °C
    assert drag == pytest.approx(0.678608, rel=1e-6)
    w1, p_el, loss, heat, e_spin, e_sync = free_rotor(Clutch.OPEN, Clutch.OPEN, w0, 250.0, 70.0, 60.0, 400.0,
                                                      mot, j, p, dt, 5.0, 7.0)
    assert w1 == pytest.approx(w0 - drag / j * dt, rel=1e-12)
    assert p_el == 0.0 and loss == 0.0 and e_sync == 7.0  # the inverter is off: the battery pays nothing
    de = 0.5 * j * (w0 * w0 - w1 * w1)
    assert e_spin == pytest.approx(5.0 + de, rel=1e-12)
    cu, iron, mech, inv = heat
    assert cu == 0.0 and inv == 0.0
    assert (iron + mech) * dt == pytest.approx(de, rel=1e-12)  # all the kinetic energy lost becomes heat
    m = params.pmsm
    phi = 1.0 + m.remanence_coeff_per_k * 40.0
    iron_w = (m.hysteresis_loss_w_per_rad_s + m.eddy_loss_w_per_rad2_s2 * w0) * w0 * phi * phi
    mech_w = (m.friction_loss_w_per_rad_s + m.windage_loss_w_per_rad3_s3 * w0 * w0) * w0
    assert iron / mech == pytest.approx(iron_w / mech_w, rel=1e-9)
    # also while a synchronisation is being given up (new state OPEN)
    assert free_rotor(Clutch.SYNCHRONISING, Clutch.OPEN, w0, 250.0, 70.0, 60.0, 400.0, mot, j, p, dt, 0.0, 0.0)[0] == w1
    # a slow rotor stops rather than turning backwards, and a stopped one stays put and cold
    w1, *_ = free_rotor(Clutch.OPEN, Clutch.OPEN, 1e-3, 0.0, 70.0, 60.0, 400.0, mot, j, p, 1.0, 0.0, 0.0)
    assert w1 == 0.0
    assert free_rotor(Clutch.OPEN, Clutch.OPEN, 0.0, 0.0, 70.0, 60.0, 400.0, mot, j, p, dt, 0.0, 0.0) == (
        0.0, 0.0, 0.0, (0.0, 0.0, 0.0, 0.0), 0.0, 0.0)


def test_free_rotor_synchronising_is_torque_limited_then_proportional(params):
    mot, p, dt = PMSM(params.pmsm), params.clutch, 0.01
    j = params.pmsm.rotor_inertia_kgm2 + params.driveline.gear_inertia_kgm2
    # from rest, far from the axle speed: the full synchronising torque (drag is zero at rest)
    w1, p_el, loss, heat, e_spin, e_sync = free_rotor(Clutch.SYNCHRONISING, Clutch.SYNCHRONISING, 0.0, 300.0,
                                                      70.0, 60.0, 400.0, mot, j, p, dt, 1.0, 2.0)
    assert w1 == pytest.approx(p.sync_torque_nm / j * dt, rel=1e-12)
    assert e_spin == 1.0
    assert loss > 0.0 and p_el == pytest.approx(0.5 * j * w1 * w1 / dt + loss, rel=1e-12)
    assert e_sync == pytest.approx(2.0 + p_el * dt, rel=1e-12)
    assert heat[0] > 0.0 and heat[3] > 0.0 and heat[1] == 0.0 and heat[2] == 0.0  # no drag at rest
    # close to the axle speed: the speed controller closes gain x dt of the slip per step (drag compensated)
    w0, wa = 295.0, 300.0
    w1, *_ = free_rotor(Clutch.SYNCHRONISING, Clutch.SYNCHRONISING, w0, wa, 70.0, 60.0, 400.0, mot, j, p, dt, 0.0, 0.0)
    assert wa - w1 == pytest.approx((wa - w0) * (1.0 - p.sync_speed_gain_per_s * dt), rel=1e-9)
    # above the axle speed it brakes the rotor, and the battery takes energy back
    w1, p_el, *_ = free_rotor(Clutch.SYNCHRONISING, Clutch.SYNCHRONISING, 305.0, wa, 70.0, 60.0, 400.0, mot, j, p, dt, 0.0, 0.0)
    assert wa < w1 < 305.0 and p_el < 0.0


def test_free_rotor_engaging_follows_the_axle(params):
    mot, p, dt = PMSM(params.pmsm), params.clutch, 0.01
    j = params.pmsm.rotor_inertia_kgm2 + params.driveline.gear_inertia_kgm2
    w0, wa = 298.0, 300.0
    w1, p_el, loss, heat, _, e_sync = free_rotor(Clutch.ENGAGING, Clutch.ENGAGING, w0, wa, 70.0, 60.0, 400.0,
                                                 mot, j, p, dt, 0.0, 0.0)
    assert w1 == wa
    drag = _drag(params, w0, 60.0)
    w_avg = 0.5 * (w0 + wa)
    # the drag at the start of the step x mean speed is what the rotor lost to iron and friction
    assert heat[1] + heat[2] == pytest.approx(drag * w_avg, rel=1e-12)
    # the inverter supplies the torque that drags the rotor along: J dw/dt plus the drag
    cu, _, _, inv = mot.losses(j * (wa - w0) / dt + drag, w_avg, 70.0, 60.0, 400.0)
    assert (heat[0], heat[3]) == (pytest.approx(cu, rel=1e-12), pytest.approx(inv, rel=1e-12))
    assert loss == pytest.approx(heat[0] + heat[3] + drag * w_avg, rel=1e-12)
    assert p_el == pytest.approx(0.5 * j * (wa * wa - w0 * w0) / dt + loss, rel=1e-12)
    assert e_sync == pytest.approx(p_el * dt, rel=1e-12)


def test_sync_power_is_drawn_exactly_while_synchronising_and_engaging(params):
    """sync_power_w (0 in the shipped plant; the sensitivity study's cost knob) adds exactly
    its power to the electrical power and to the inverter's heat in the synchronising and
    engaging steps, and nothing while the clutch is open."""
    import dataclasses

    mot, dt = PMSM(params.pmsm), 0.01
    j = params.pmsm.rotor_inertia_kgm2 + params.driveline.gear_inertia_kgm2
    costly = dataclasses.replace(params.clutch, sync_power_w=2500.0)
    assert params.clutch.sync_power_w == 0.0
    for state, w0 in ((Clutch.SYNCHRONISING, 200.0), (Clutch.ENGAGING, 298.0)):
        a = free_rotor(state, state, w0, 300.0, 70.0, 60.0, 400.0, mot, j, params.clutch, dt, 0.0, 0.0)
        b = free_rotor(state, state, w0, 300.0, 70.0, 60.0, 400.0, mot, j, costly, dt, 0.0, 0.0)
        assert b[0] == a[0]                                    # the rotor moves the same
        assert b[1] - a[1] == pytest.approx(2500.0, rel=1e-12)  # electrical power
        assert b[2] - a[2] == pytest.approx(2500.0, rel=1e-12)  # loss
        assert b[3][3] - a[3][3] == pytest.approx(2500.0, rel=1e-12) and b[3][:3] == a[3][:3]  # inverter heat
        assert b[5] - a[5] == pytest.approx(2500.0 * dt, rel=1e-9)  # e_sync
    a = free_rotor(Clutch.OPEN, Clutch.OPEN, 200.0, 300.0, 70.0, 60.0, 400.0, mot, j, costly, dt, 0.0, 0.0)
    assert a[1] == 0.0 and a[2] == 0.0


def test_a_whole_synchronisation_costs_the_sync_power_times_its_duration(params):
    """In the plant: one open-close sequence with 2.5 kW more costs 2.5 kW x the steps it
    spent synchronising and engaging, and the energy balance still closes."""
    import dataclasses

    from vehicle_sim.plant.model import Plant

    def one(clutch_params):
        plant = Plant(dataclasses.replace(params, clutch=clutch_params))
        s = plant.initial_state()
        s.v = V
        s.w_front = plant.lon.motor_speed(V)
        s, _ = cruise(plant, s, True, 20)
        s, _ = cruise(plant, s, False, 200)
        e0 = s.e_sync
        s, closing = cruise(plant, s, True, 150)
        steps = sum(st.clutch in (Clutch.SYNCHRONISING, Clutch.ENGAGING) for st, _ in closing)
        return s.e_sync - e0, steps

    base, n0 = one(params.clutch)
    costly, n1 = one(dataclasses.replace(params.clutch, sync_power_w=2500.0))
    assert n0 == n1 and 30 < n0 < 100
    assert costly - base == pytest.approx(2500.0 * n0 * DT, rel=0.02)
