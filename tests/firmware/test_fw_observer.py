"""Thermal observer (eq. 4.6): eigenvalues, the Euler bound, the discretisation, correction and fallback."""

import math

import numpy as np
import pytest

from firmware_py.core import observer as obs
from firmware_py.core.calibration import load_ecu


@pytest.fixture(scope="module")
def p():
    return load_ecu().observer


def test_thesis_parameters(p):
    assert (p.alpha_per_s, p.beta_c_per_ws, p.gamma_per_s, p.delta_per_s) == (3.85e-3, 1.375e-5, 0.03, 0.07)


def test_eigenvalues_eq_4_8(p):
    lam = obs.eigenvalues(p)
    assert lam == pytest.approx([-0.1012, -0.0039, -0.0027], abs=1e-4)


def test_euler_stability_bound_eq_4_15_4_16(p):
    assert obs.max_stable_step(p) == pytest.approx(2 / 0.1012, rel=1e-3)  # 19.8 s: "ΔT < 20 s"
    assert obs.euler_stable(p, 0.01) and obs.euler_stable(p, 1.0) and obs.euler_stable(p, 19.0)
    assert not obs.euler_stable(p, 20.0)


def test_step_is_euler_of_eq_4_6(p):
    s = obs.ObserverState(80.0, 50.0, 40.0, obs.SensorCheck(), obs.SensorCheck())
    dt, n_f, m_f, n_r, m_r, amb = 1.0, 3000.0, 100.0, 2000.0, -50.0, 20.0
    s1 = obs.step(p, s, dt, 0.0, n_f, m_f, n_r, m_r, amb)  # no measurements: open loop
    w_f, w_r = n_f * math.pi / 30, n_r * math.pi / 30
    x = np.array([80.0, 50.0, 40.0])
    u = np.array([p.beta_c_per_ws * abs(w_f * m_f), p.beta_c_per_ws * abs(w_r * m_r), p.delta_per_s * amb])
    x1 = x + dt * (obs.system_matrix(p) @ x + u)   # eq. 4.14 with A of eq. 4.7
    assert [s1.t_front, s1.t_rear, s1.t_cool] == pytest.approx(x1.tolist())


def test_steady_state_without_load_is_ambient(p):
    s = obs.initial_state(p, 90.0, 70.0, 25.0)
    for k in range(10000):  # 10 000 s at 1 s steps
        s = obs.step(p, s, 1.0, float(k), 0.0, 0.0, 0.0, 0.0, 25.0)
    assert [s.t_front, s.t_rear, s.t_cool] == pytest.approx([25.0] * 3, abs=1e-3)


def _corrected(p, meas_f, meas_r, steps=6000, valid=True):
    s = obs.initial_state(p, 30.0, 30.0, 25.0)
    for k in range(steps):
        mf = meas_f(k) if callable(meas_f) else meas_f
        s = obs.step(p, s, 0.01, k * 0.01, 0.0, 0.0, 0.0, 0.0, 25.0, mf, meas_r, valid, valid)
    return s


def test_correction_pulls_towards_a_plausible_measurement(p):
    s = _corrected(p, 50.0, 30.0, steps=3000)  # 30 s with the front reading 50 °C, the estimate at 30
    assert s.front.plausible
    open_loop = _corrected(p, math.nan, math.nan, steps=3000)
    # K = 0.02 1/s for 30 s closes 1 - exp(-0.6) = 45 % of the ~20 K gap
    assert s.t_front - open_loop.t_front == pytest.approx(0.45 * 20, abs=1.5)


def test_frozen_reading_while_the_model_moves_is_stuck(p):
    s = obs.initial_state(p, 30.0, 30.0, 25.0)
    for k in range(9000):  # 90 s of heavy load on the front, its sensor frozen at 30 °C
        s = obs.step(p, s, 0.01, k * 0.01, 4000.0, 120.0, 0.0, 0.0, 25.0, 30.0, 30.0)
    assert not s.front.plausible      # the model heated by far more than 5 K: stuck
    assert s.rear.plausible           # the idle rear agrees with its constant reading


@pytest.mark.parametrize("meas, why", [(math.nan, "missing"), (500.0, "out of range"), (-80.0, "out of range")])
def test_implausible_measurement_falls_back_to_open_loop(p, meas, why):
    s = _corrected(p, meas, meas)
    ref = _corrected(p, math.nan, math.nan)
    assert not s.front.plausible and not s.rear.plausible
    assert s.t_front == pytest.approx(ref.t_front) and s.t_rear == pytest.approx(ref.t_rear)


def test_jumping_measurement_is_rejected(p):
    s = _corrected(p, lambda k: 30.0 if k % 200 < 100 else 90.0, 30.0, steps=150)  # jumps by 60 K in 10 ms
    assert not s.front.plausible


def test_a_reading_that_rises_in_its_own_steps_stays_plausible(p):
    """The stator temperature comes every 100 ms in 0.1 K steps: a reading rising at
    1 K/s moves 0.1 K at once every 10th step, which is no jump (a regression: the rate
    was taken over one 10 ms step, 10 K/s)."""
    seen = []
    s = obs.initial_state(p, 30.0, 30.0, 25.0)
    for k in range(3000):
        mf = 30.0 + round(int(k / 10) * 0.1, 1)  # +0.1 K every 100 ms
        s = obs.step(p, s, 0.01, k * 0.01, 0.0, 0.0, 0.0, 0.0, 25.0, min(mf, 50.0), 30.0)
        seen.append(s.front.plausible)
    assert all(seen)


def test_invalid_flag_means_open_loop(p):
    s = _corrected(p, 60.0, 60.0, valid=False)
    assert not s.front.plausible
