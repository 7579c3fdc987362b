"""Longitudinal vehicle dynamics (thesis §2.1-2.2, eq. 2.1-2.7).

    m_eq dv/dt = F_x,f + F_x,r - F_aero - R_x - m g sin(phi) - F_brake      (2.1)
    F_aero = 1/2 rho c_d A_F (v + v_wind) |v + v_wind|                     (2.2)
    R_x    = f m g cos(phi)                                                (2.3)
    M_wheel = M_EM i_tr i_df eta_PT   (traction; / eta_PT when recuperating) (2.7)

m_eq adds the rotating inertias (wheels, and rotor + gears of every motor that
is coupled to its axle) referred to the vehicle's translation.
"""

from __future__ import annotations

import math

from vehicle_sim.plant.parameters import DrivelineParams, PMSMParams, VehicleParams


class Longitudinal:
    __slots__ = (
        "_grade_at",
        "eta",
        "f_roll",
        "g",
        "j_motor_side",
        "k_aero",
        "m_axle_motor",
        "m_static",
        "mass",
        "r",
        "ratio",
    )

    def __init__(self, v: VehicleParams, d: DrivelineParams, m: PMSMParams) -> None:
        self.mass = v.mass_kg
        self.g = v.gravity_ms2
        self.r = v.wheel_radius_m
        self.ratio = d.ratio
        self.eta = d.eta_pt
        self.k_aero = 0.5 * v.air_density_kgm3 * v.drag_coefficient * v.frontal_area_m2
        self.f_roll = v.rolling_resistance
        # Translational equivalent of the inertias that always turn with the wheels.
        self.m_static = v.mass_kg + 4.0 * v.wheel_inertia_kgm2 / v.wheel_radius_m**2
        # ...and of one motor's rotor + reduction gear, when its clutch is closed.
        self.j_motor_side = m.rotor_inertia_kgm2 + d.gear_inertia_kgm2
        self.m_axle_motor = self.j_motor_side * (d.ratio / v.wheel_radius_m) ** 2
        # The forces at the last grade asked: a cycle's grade changes seldom, and atan, cos and sin
        # of it every step were a twentieth of the plant's time.
        self._grade_at: tuple[float, tuple[float, float]] = (math.nan, (0.0, 0.0))

    def motor_speed(self, v: float) -> float:
        """Motor speed (rad/s) of a coupled motor at vehicle speed v (no slip, eq. 2.4)."""
        return v * self.ratio / self.r

    def wheel_force(self, m_em: float) -> float:
        """Tractive force (N) of one axle from its motor torque (eq. 2.7)."""
        if m_em >= 0.0:
            return m_em * self.ratio * self.eta / self.r
        return m_em * self.ratio / (self.eta * self.r)

    def aero(self, v: float, wind: float = 0.0) -> float:
        u = v + wind
        return self.k_aero * u * abs(u)

    def grade_forces(self, grade_pct: float) -> tuple[float, float]:
        """(rolling resistance, gravity component) in N for a grade in percent."""
        at, forces = self._grade_at
        if grade_pct == at:
            return forces
        phi = math.atan(grade_pct * 0.01)
        mg = self.mass * self.g
        forces = (self.f_roll * mg * math.cos(phi), mg * math.sin(phi))
        self._grade_at = (grade_pct, forces)
        return forces

    def equivalent_mass(self, front_coupled: bool) -> float:
        return self.m_static + self.m_axle_motor * (2.0 if front_coupled else 1.0)
