"""The ECU's inputs and outputs, in the units of the DBC signals they come from.

Field names follow the signal names of ``dbc/opener.dbc`` (snake case), so the
CAN layer maps frames to these structures without a second list of names.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from enum import IntEnum


class ClutchState(IntEnum):
    """Front dog clutch as reported by the vehicle."""

    OPEN = 0
    SYNCHRONISING = 1
    ENGAGING = 2
    CLOSED = 3
    DISENGAGING = 4


class EcuMode(IntEnum):
    INIT = 0
    NORMAL = 1
    DEGRADED = 2        # an input is substituted or held
    SAFE_STOP = 3       # traction torque ramped to zero


@dataclass(slots=True)
class Inputs:
    """One 10 ms snapshot of what the ECU receives."""

    accel_pedal_pct: float = 0.0
    brake_pedal_pct: float = 0.0
    vehicle_speed_kmh: float = 0.0
    road_grade_pct: float = 0.0
    ambient_c: float = 25.0
    front_speed_rpm: float = 0.0
    rear_speed_rpm: float = 0.0
    front_torque_nm: float = 0.0
    rear_torque_nm: float = 0.0
    front_stator_c: float = 25.0
    rear_stator_c: float = 25.0
    front_rotor_c: float = 25.0
    rear_rotor_c: float = 25.0
    front_dc_current_a: float = 0.0
    rear_dc_current_a: float = 0.0
    front_motor_state: int = 1
    rear_motor_state: int = 1
    battery_voltage_v: float = 305.0
    battery_current_a: float = 0.0
    battery_soc_pct: float = 80.0
    discharge_limit_kw: float = 120.0
    charge_limit_kw: float = 60.0
    clutch_state: int = int(ClutchState.CLOSED)
    rear_clutch_closed: bool = True
    brake_decel_request_ms2: float = 0.0
    regen_request_nm: float = 0.0
    friction_brake_active: bool = False
    # From the supervision of the inputs (not from a frame): what the ECU may rely on.
    supervision_mode: int = int(EcuMode.NORMAL)
    front_stator_valid: bool = True
    rear_stator_valid: bool = True


@dataclass(slots=True)
class Outputs:
    """What the ECU commands and publishes after one step."""

    torque_cmd_front_nm: float = 0.0
    torque_cmd_rear_nm: float = 0.0
    front_clutch_close: bool = True
    sync_request: bool = False
    u_f: float = 0.5
    split_mode: int = 1            # 0: one motor (rear), 1: two motors, 2: front only
    ecu_mode: int = int(EcuMode.INIT)
    switch_count: int = 0
    torque_demand_nm: float = 0.0
    t_stat_front_est_c: float = 25.0
    t_stat_rear_est_c: float = 25.0
    t_cool_est_c: float = 25.0
    observer_closed_loop: bool = False     # at least one stator measurement corrects the observer
    front_stator_plausible: bool = False   # the front stator reading passes the observer's checks
    rear_stator_plausible: bool = False
    derate_front: float = 1.0
    derate_rear: float = 1.0
    limit_flags: int = 0           # bit 0 envelope, 1 derating, 2 battery discharge, 3 battery charge


INPUT_FIELDS = tuple(f.name for f in fields(Inputs))
OUTPUT_FIELDS = tuple(f.name for f in fields(Outputs))

LIMIT_ENVELOPE = 1
LIMIT_DERATING = 2
LIMIT_DISCHARGE = 4
LIMIT_CHARGE = 8
