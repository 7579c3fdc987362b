"""Split strategies on synthetic torque traces, and the lookup against brute force."""

import math
import random

import numpy as np
import pytest

from firmware_py.core.calibration import load_calibration
from firmware_py.core.limits import envelope_torque
from firmware_py.core.split import SplitState, decide, feasible_split, hysteresis_bounds, lookup, threshold_torque


@pytest.fixture(scope="module")
def cal():
    return load_calibration()


def run(design, mm, torques, speed_rpm=3000.0, dt=0.01):
    st = SplitState()
    out = []
    for k, m in enumerate(torques):
        u, st = decide(design, mm, st, m, speed_rpm, 305.0, 60.0, 60.0, k * dt)
        out.append(u)
    return np.array(out), st


def test_suboptimal_switches_at_the_threshold(cal):
    mm = cal.motor_map
    thr = threshold_torque(mm, 3000.0)
    u, st = run(cal.design("BM2"), mm, [thr - 1, thr + 1, thr - 1, thr + 1])
    assert u.tolist() == [0.0, 0.5, 0.0, 0.5] and st.switches == 3


def test_threshold_hysteresis_never_switches_inside_the_band(cal):
    mm, d = cal.motor_map, cal.design("BM13")
    n = 3000.0
    f, g = hysteresis_bounds(threshold_torque(mm, n), n, d.alpha_nm, d.beta_nm, mm.envelope.max_speed_rpm)
    assert f - g == pytest.approx(2 * 40 - 2 * 30 * n / 10000)  # eq. 3.6/3.7 at this speed
    rng = np.random.default_rng(3)
    inside = rng.uniform(g + 0.01, f - 0.01, 2000)
    u, st = run(d, mm, inside)
    assert st.switches == 0 and np.all(u == 0.0)       # starts in one-motor mode and stays
    u, st = run(d, mm, np.concatenate([inside[:1], [f + 1], inside]))
    assert st.switches == 1 and np.all(u[1:] == 0.5)   # once up, stays up inside the band
    u, st = run(d, mm, np.concatenate([inside[:1], [f + 1], inside, [g - 1]]))
    assert st.switches == 2 and u[-1] == 0.0


def test_band_shape_eq_3_6_3_7():
    f0, g0 = hysteresis_bounds(50.0, 0.0, 40.0, 10.0, 10000.0)
    f1, g1 = hysteresis_bounds(50.0, 10000.0, 40.0, 10.0, 10000.0)
    assert (f0, g0, f1, g1) == (90.0, 10.0, 60.0, 40.0)


@pytest.mark.parametrize("name, dt_s", [("BM6", 30.0), ("BM9", 5.0), ("BM11", 1.0)])
def test_time_hysteresis_no_switch_sooner_than_dt(cal, name, dt_s):
    mm, d = cal.motor_map, cal.design(name)
    thr = threshold_torque(mm, 3000.0)
    # a demand that crosses the threshold every 0.3 s for 120 s
    torques = [thr + (20 if (k // 30) % 2 else -20) for k in range(12000)]
    u, st = run(d, mm, torques)
    t_sw = np.nonzero(np.diff(u) != 0)[0] * 0.01
    assert st.switches >= 2
    assert np.min(np.diff(t_sw)) >= dt_s - 1e-9
    assert np.min(np.diff(t_sw)) < dt_s + 0.31  # and it does switch as soon as allowed


def test_threshold_time_combines_both(cal):
    mm, d = cal.motor_map, cal.design("BM13T")
    n = 3000.0
    f, g = hysteresis_bounds(threshold_torque(mm, n), n, d.alpha_nm, d.beta_nm, mm.envelope.max_speed_rpm)
    torques = [f + 1 if (k // 50) % 2 else g - 1 for k in range(3000)]  # out of the band every 0.5 s
    u, _st = run(d, mm, torques, n)
    t_sw = np.nonzero(np.diff(u) != 0)[0] * 0.01
    assert np.min(np.diff(t_sw)) >= d.dt_s - 1e-9


def test_constant_designs(cal):
    mm = cal.motor_map
    for name, val in (("BM3", 1.0), ("BM4", 0.0), ("BM5", 0.5)):
        u, st = run(cal.design(name), mm, [0.0, 100.0, -50.0, 300.0])
        assert np.all(u == val) and st.switches == 0


def test_optimal_rear_only_recuperation_keeps_front_decoupled(cal):
    u, _ = run(cal.design("BM1"), cal.motor_map, [-80.0, -10.0])
    assert np.all(u == 0.0)


def test_a_demand_one_motor_cannot_carry_forces_two_motors(cal):
    mm = cal.motor_map
    st = SplitState()
    _, st = decide(cal.design("BM13"), mm, st, 10.0, 3000.0, 305.0, 60, 60, 0.0, single_limit=150.0)
    u, st = decide(cal.design("BM13"), mm, st, 160.0, 3000.0, 305.0, 60, 60, 0.01, single_limit=150.0)
    assert u == 0.5
    u, _ = decide(cal.design("BM1"), mm, SplitState(), 160.0, 3000.0, 305.0, 60, 60, 0.0, single_limit=100.0)
    assert u * 160 <= 100 and (1 - u) * 160 <= 100


def test_first_decision_is_not_a_switch(cal):
    _u, st = run(cal.design("BM5"), cal.motor_map, [10.0])
    assert st.switches == 0


def test_lookup_against_brute_force_on_random_points(cal, params):
    """The table's choice costs at most a hair more than the true optimum at any point."""
    from dbc.common.units import RPM
    from vehicle_sim.bench.offline.policies import U_GRID, best_split
    from vehicle_sim.plant.pmsm import PMSM

    motor = PMSM(params.pmsm)
    mm = cal.motor_map
    rng = random.Random(11)
    worse = []
    for _ in range(400):
        n = rng.uniform(100, 9400)
        w = n * RPM
        v = rng.uniform(265, 340)
        tf, tr = rng.uniform(25, 130), rng.uniform(25, 130)
        m = rng.uniform(1, 2 * motor.max_torque(w, v, 60.0))
        u_tab = lookup(mm.traction, m, n, v, tf, tr)
        lim = envelope_torque(mm.envelope, n, v)
        if max(u_tab, 1 - u_tab) * m > lim or (u_tab == 0 and m > lim):
            u_tab = feasible_split(mm.uf_grid, m, lim)  # what decide() does with an infeasible entry
        u_opt = best_split(motor, m, w, tf, 60.0, tr, 60.0, v, U_GRID)

        def p(u):
            mf, mr = u * m, (1 - u) * m
            if max(mf, mr) > motor.max_torque(w, v, 60.0) + 1e-9:
                return math.inf
            out = mr * w + motor.loss(mr, w, tr, 60.0, v)
            return out + (mf * w + motor.loss(mf, w, tf, 60.0, v) if u > 0 else 0.0)

        worse.append((p(u_tab) - p(u_opt)) / (m * w))
    worse = np.array(worse)
    assert np.all(np.isfinite(worse))
    assert np.median(worse) == 0.0           # usually the same choice
    assert np.max(worse) < 0.02              # never more than 2 % of the mechanical power (grid rounding)
