"""Thermal observer of the two stators and the coolant (thesis eq. 4.6, §4.2).

    dT_f/dt = -α (T_f - T_c) + β |ω_f M_f|
    dT_r/dt = -α (T_r - T_c) + β |ω_r M_r|
    dT_c/dt =  γ ((T_f + T_r)/2 - T_c) - δ (T_c - T_amb)

discretised by explicit Euler (eq. 4.13/4.14) at the ECU step and fed by the
measured torques and speeds; rotor temperatures are held constant (§4.2.2).
With a correction gain K > 0 each stator estimate is pulled towards its
measurement, T += K (T_meas - T) ΔT, but only while that sensor is plausible:
present, finite, inside the plausible range, within ``max_deviation_k`` of the
estimate, not jumping faster than a stator can heat, and not stuck while the
open-loop model says the temperature moved.
Otherwise that stator runs open loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dbc.common.units import RPM
from firmware_py.core.calibration import ObserverParams

READING_LSB_K = 0.1     # resolution of the stator temperature signals (dbc/opener.dbc)
STUCK_MIN_MOVE_K = 5.0


def system_matrix(p: ObserverParams) -> np.ndarray:
    """A of eq. 4.7 for the state (T_f,stat, T_r,stat, T_cooling)."""
    a, g, d = p.alpha_per_s, p.gamma_per_s, p.delta_per_s
    return np.array([[-a, 0.0, a], [0.0, -a, a], [g / 2, g / 2, -g - d]])


def eigenvalues(p: ObserverParams) -> np.ndarray:
    return np.sort(np.linalg.eigvals(system_matrix(p)).real)


def max_stable_step(p: ObserverParams) -> float:
    """Largest Euler step with |1 + ΔT λ| < 1 for every (real) eigenvalue (eq. 4.15)."""
    return float(2.0 / np.max(np.abs(eigenvalues(p))))


def euler_stable(p: ObserverParams, dt: float) -> bool:
    return bool(np.all(np.abs(1.0 + dt * eigenvalues(p)) < 1.0))


@dataclass(slots=True)
class SensorCheck:
    """Plausibility memory of one stator sensor."""

    last: float = math.nan
    last_change_t: float = 0.0
    model_drift: float = 0.0   # open-loop model change since the reading last changed
    plausible: bool = False


@dataclass(slots=True)
class ObserverState:
    t_front: float
    t_rear: float
    t_cool: float
    front: SensorCheck
    rear: SensorCheck
    initialised: bool = True


def initial_state(p: ObserverParams, t_front_meas: float, t_rear_meas: float, ambient: float) -> ObserverState:
    """Start from the measurements where they are plausible, else from ambient."""
    def ok(x: float) -> bool:
        return x == x and p.plausible_min_c <= x <= p.plausible_max_c
    tf = t_front_meas if ok(t_front_meas) else ambient
    tr = t_rear_meas if ok(t_rear_meas) else ambient
    # The coolant is no warmer than the coolest stator it cools.
    return ObserverState(tf, tr, min(tf, tr), SensorCheck(), SensorCheck())


def _check(p: ObserverParams, c: SensorCheck, meas: float, valid: bool, model_delta: float,
           est: float, now: float, dt: float) -> SensorCheck:
    """Is this reading usable? ``model_delta`` is the open-loop model's change this step:
    a reading that stays frozen while the model says the stator moved is stuck; one
    that jumps faster than a stator can heat, or lands far from the estimate, is not
    believed either (a stator does not gain 25 K that the model cannot explain)."""
    if not valid or meas != meas or not (p.plausible_min_c <= meas <= p.plausible_max_c):
        return SensorCheck(math.nan, now, 0.0, False)
    if abs(meas - est) > p.max_deviation_k:
        return SensorCheck(meas, now, 0.0, False)
    if c.last == c.last:
        # The rate over the time since the reading last changed: the temperatures come
        # every 100 ms and in 0.1 K steps, so one step of 10 ms would see 10 K/s.
        since = max(dt, now - c.last_change_t)
        if abs(meas - c.last) > p.max_rate_c_per_s * since + READING_LSB_K + 1e-9:
            return SensorCheck(meas, now, 0.0, False)  # jumped: reject this reading
        if meas == c.last:
            drift = c.model_drift + model_delta
            stuck = now - c.last_change_t >= p.stuck_time_s and abs(drift) > STUCK_MIN_MOVE_K
            return SensorCheck(c.last, c.last_change_t, drift, not stuck)
    return SensorCheck(meas, now, 0.0, True)


def step(p: ObserverParams, s: ObserverState, dt: float, now: float,
         speed_front_rpm: float, torque_front_nm: float, speed_rear_rpm: float, torque_rear_nm: float,
         ambient_c: float, t_front_meas: float = math.nan, t_rear_meas: float = math.nan,
         front_valid: bool = True, rear_valid: bool = True) -> ObserverState:
    """One Euler step of eq. 4.6 (+ correction where the sensor is plausible)."""
    a, b, g, d = p.alpha_per_s, p.beta_c_per_ws, p.gamma_per_s, p.delta_per_s
    tf, tr, tc = s.t_front, s.t_rear, s.t_cool
    qf = abs(speed_front_rpm * RPM * torque_front_nm)
    qr = abs(speed_rear_rpm * RPM * torque_rear_nm)
    if ambient_c != ambient_c:
        ambient_c = tc  # no ambient reading: no pull towards it
    dtf = -a * (tf - tc) + b * qf
    dtr = -a * (tr - tc) + b * qr
    dtc = g * ((tf + tr) * 0.5 - tc) - d * (tc - ambient_c)
    ntf, ntr, ntc = tf + dtf * dt, tr + dtr * dt, tc + dtc * dt
    k = p.correction_gain_per_s
    cf, cr = s.front, s.rear
    if k > 0.0:
        cf = _check(p, s.front, t_front_meas, front_valid, dtf * dt, ntf, now, dt)
        cr = _check(p, s.rear, t_rear_meas, rear_valid, dtr * dt, ntr, now, dt)
        kd = k * dt
        if cf.plausible:
            ntf += kd * (t_front_meas - ntf)
        if cr.plausible:
            ntr += kd * (t_rear_meas - ntr)
    return ObserverState(ntf, ntr, ntc, cf, cr)
