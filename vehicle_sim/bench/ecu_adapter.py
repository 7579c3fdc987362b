"""Software in the loop: the real ECU code driven in-process by the plant's sensors.

The adapter only converts units between the plant's physics (m/s, rad/s, W,
SOC 0-1) and the ECU's signals (the DBC's km/h, rpm, kW, %), and hands the ECU
the tick time; the ECU itself is unchanged from the process that runs on CAN.
"""

from __future__ import annotations

import math

from firmware_py.energy_manager import EnergyManager
from firmware_py.signals import Inputs

from ..plant import DT, Sensors
from .reference_controller import Commands

RAD_S_TO_RPM = 30.0 / math.pi


def sensors_to_inputs(s: Sensors) -> Inputs:
    return Inputs(
        accel_pedal_pct=s.accel_pedal_pct, brake_pedal_pct=s.brake_pedal_pct,
        vehicle_speed_kmh=s.v * 3.6, road_grade_pct=s.grade_pct, ambient_c=s.ambient_c,
        front_speed_rpm=s.w_front * RAD_S_TO_RPM, rear_speed_rpm=s.w_rear * RAD_S_TO_RPM,
        front_torque_nm=s.m_front, rear_torque_nm=s.m_rear,
        front_stator_c=s.t_stat_f, rear_stator_c=s.t_stat_r, front_rotor_c=s.t_rot_f, rear_rotor_c=s.t_rot_r,
        front_dc_current_a=s.i_dc_front, rear_dc_current_a=s.i_dc_rear,
        battery_voltage_v=s.v_dc, battery_current_a=s.i_batt, battery_soc_pct=s.soc * 100.0,
        discharge_limit_kw=s.discharge_limit_w / 1000.0, charge_limit_kw=s.charge_limit_w / 1000.0,
        clutch_state=s.clutch, brake_decel_request_ms2=s.a_brake_req, regen_request_nm=s.regen_request_nm,
        friction_brake_active=s.friction_force_n > 0.0,
    )


class EcuController:
    """Bench controller wrapping an EnergyManager; ``step(sensors) -> Commands``."""

    def __init__(self, em: EnergyManager, dt: float = DT) -> None:
        self.em = em
        self.dt = dt
        self.k = 0
        self.name = em.strategy
        self.last = None

    def step(self, s: Sensors) -> Commands:
        out = self.em.step(sensors_to_inputs(s), self.k * self.dt)
        self.k += 1
        self.last = out
        return Commands(out.torque_cmd_front_nm, out.torque_cmd_rear_nm, out.front_clutch_close,
                        out.sync_request, out.u_f, out.torque_demand_nm)


def ecu_factory(calibration, strategy: str):
    """make_controller for run_offline: a fresh EnergyManager per run."""
    return lambda plant: EcuController(EnergyManager(calibration, strategy))
