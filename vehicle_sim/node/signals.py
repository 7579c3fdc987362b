"""What the vehicle's ECUs put on the bus: plant sensors in the DBC's signal units.

Names are the DBC's signal names (the same as the ECU's ``Inputs`` fields),
so this is the one place where the plant's physics units (m/s, rad/s, W,
SOC 0-1) become the bus's (km/h, rpm, kW, %).
"""

from __future__ import annotations

from dbc.common.units import RAD_S_TO_RPM
from vehicle_sim.plant.model import Clutch, Sensors

MOTOR_OFF, MOTOR_TORQUE, MOTOR_SPEED, MOTOR_FAULT = 0, 1, 2, 3


def motor_states(clutch: int) -> tuple[int, int]:
    """(front, rear) inverter state: the front speed-controls while synchronising/engaging."""
    if clutch in (Clutch.SYNCHRONISING, Clutch.ENGAGING):
        front = MOTOR_SPEED
    elif clutch == Clutch.OPEN:
        front = MOTOR_OFF
    else:
        front = MOTOR_TORQUE
    return front, MOTOR_TORQUE


def sensor_signals(s: Sensors) -> dict[str, float]:
    front_state, rear_state = motor_states(s.clutch)
    return {
        "accel_pedal_pct": s.accel_pedal_pct,
        "brake_pedal_pct": s.brake_pedal_pct,
        "vehicle_speed_kmh": s.v * 3.6,
        "road_grade_pct": s.grade_pct,
        "ambient_c": s.ambient_c,
        "front_speed_rpm": s.w_front * RAD_S_TO_RPM,
        "rear_speed_rpm": s.w_rear * RAD_S_TO_RPM,
        "front_torque_nm": s.m_front,
        "rear_torque_nm": s.m_rear,
        "front_dc_current_a": s.i_dc_front,
        "rear_dc_current_a": s.i_dc_rear,
        "front_motor_state": front_state,
        "rear_motor_state": rear_state,
        "front_stator_c": s.t_stat_f,
        "rear_stator_c": s.t_stat_r,
        "front_rotor_c": s.t_rot_f,
        "rear_rotor_c": s.t_rot_r,
        "battery_voltage_v": s.v_dc,
        "battery_current_a": s.i_batt,
        "battery_soc_pct": s.soc * 100.0,
        "discharge_limit_kw": s.discharge_limit_w / 1000.0,
        "charge_limit_kw": s.charge_limit_w / 1000.0,
        "clutch_state": s.clutch,
        "rear_clutch_closed": 1,
        "brake_decel_request_ms2": s.a_brake_req,
        "regen_request_nm": s.regen_request_nm,
        "friction_brake_active": 1 if s.friction_force_n > 0.0 else 0,
        "friction_brake_force_n": max(s.friction_force_n, 0.0),
    }
