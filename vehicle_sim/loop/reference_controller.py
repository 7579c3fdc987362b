"""A minimal bench-side controller for validating the plant with reference policies.

It does what any energy manager must do, and nothing more: the pedal map
(accelerator % x the sum of both motors' maximum torque at this speed), the
ESP-hev recuperation request while braking, a split u_f from the policy, the
front clutch commanded closed whenever u_f > 0, and the rear motor carrying
the whole demand (within its envelope) while the front clutch is not closed.
The real ECU (firmware_py) adds calibration tables, hysteresis, supervision
and protection on top.
"""

from __future__ import annotations

from vehicle_sim.loop.controller import Commands
from vehicle_sim.plant.model import Clutch, Plant, Sensors


class ReferenceController:
    def __init__(self, plant: Plant, policy) -> None:
        self.plant = plant
        self.motor = plant.motor
        self.policy = policy
        self.both_regen = plant.both_regen
        self.name = policy.name

    def step(self, s: Sensors) -> Commands:
        w = s.w_rear
        m_max = self.motor.max_torque(w, s.v_dc, s.t_rot_r)
        if s.brake_pedal_pct > 0.0:
            m_dem = s.regen_request_nm
        else:
            m_dem = 0.01 * s.accel_pedal_pct * 2.0 * m_max
            if w > 1.0 and m_dem * w > 0.92 * s.discharge_limit_w:
                m_dem = 0.92 * s.discharge_limit_w / w
        u = self.policy.split(m_dem, s)
        if m_dem < 0.0 and not self.both_regen:
            m_f, m_r = 0.0, m_dem
        else:
            m_f = u * m_dem
            m_r = m_dem - m_f
        if s.clutch != Clutch.CLOSED:
            # Front not (yet) on the axle: the rear carries the demand within its limits.
            m_r = max(-m_max, min(m_max, m_dem if (m_dem >= 0.0 or self.both_regen) else m_r))
            m_f = 0.0
        return Commands(m_f, m_r, u > 0.0, False, u, m_dem)
