"""Protection: torque limits and the allocation of the demand to the two motors.

Pure functions. The ECU's picture of the motor is the envelope of its
calibration (motor_map metadata), not the plant: 210 Nm to the corner speed,
rated power above it (proportional to V_DC below the nominal voltage), a taper
to zero at the maximum speed. On top come the stator-temperature derating and
the battery's power limits. ``allocate`` then splits a demand so that front +
rear equals it whenever the limits allow, and never exceeds a limit.
"""

from __future__ import annotations

import math

from dbc.common.units import RPM
from firmware_py.core.calibration import Derating
from firmware_py.core.motor_map import Envelope


def envelope_torque(env: Envelope, speed_rpm: float, v_dc: float) -> float:
    """Torque limit magnitude (Nm) of one motor, motor and generator mode alike."""
    n = speed_rpm if speed_rpm >= 0.0 else -speed_rpm
    if n >= env.max_speed_rpm:
        return 0.0
    p_max = env.rated_power_w if v_dc >= env.nominal_dc_voltage_v else env.rated_power_w * max(v_dc, 0.0) / env.nominal_dc_voltage_v
    w = n * RPM
    m = env.peak_torque_nm if w * env.peak_torque_nm <= p_max else p_max / w
    if n > env.taper_start_rpm:
        m *= (env.max_speed_rpm - n) / (env.max_speed_rpm - env.taper_start_rpm)
    return m


def derate_factor(d: Derating, t_stator_c: float) -> float:
    """1 below the start temperature, linear to 0 at the zero temperature."""
    if t_stator_c <= d.stator_start_c:
        return 1.0
    if t_stator_c >= d.stator_zero_c:
        return 0.0
    return (d.stator_zero_c - t_stator_c) / (d.stator_zero_c - d.stator_start_c)


def battery_torque_limits(speed_rpm: float, discharge_w: float, charge_w: float, efficiency: float) -> tuple[float, float]:
    """(traction, recuperation) limits on the *total* motor torque from the battery's power limits.

    Traction: electrical power ~ M w / eta <= discharge limit. Recuperation:
    the electrical power returned is below the mechanical |M w|, so
    |M w| <= charge limit keeps it inside."""
    w = abs(speed_rpm) * RPM
    if w < 1.0:
        return math.inf, math.inf  # at standstill the limits bind on losses only
    dis = max(discharge_w, 0.0) * efficiency / w
    chg = max(charge_w, 0.0) / w
    return dis, chg


def allocate(demand: float, u_f: float, lim_f: float, lim_r: float) -> tuple[float, float]:
    """Split ``demand`` (Nm, signed) by u_f between front and rear with magnitude
    limits lim_f, lim_r (>= 0). What one motor cannot take goes to the other;
    the result never exceeds a limit and sums to the demand when they allow."""
    m_f = u_f * demand
    m_r = demand - m_f
    if demand >= 0.0:
        if m_f > lim_f:
            m_r += m_f - lim_f
            m_f = lim_f
        if m_r > lim_r:
            m_f = min(lim_f, m_f + (m_r - lim_r))
            m_r = lim_r
    else:
        if m_f < -lim_f:
            m_r += m_f + lim_f
            m_f = -lim_f
        if m_r < -lim_r:
            m_f = max(-lim_f, m_f + (m_r + lim_r))
            m_r = -lim_r
    return m_f, m_r
