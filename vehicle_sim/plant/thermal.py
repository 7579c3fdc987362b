"""Thermal plant: stator and rotor of each motor on one coolant loop.

    C_s dT_s/dt = P_cu + (1-s) P_fe - G_sc (T_s - T_c) - G_rs (T_s - T_r)
    C_r dT_r/dt = s P_fe + P_m      - G_rs (T_r - T_s) - G_rc (T_r - T_c)
    C_c dT_c/dt = sum_i [G_sc (T_s,i - T_c) + G_rc (T_r,i - T_c) + P_inv,i]
                  - (G_rad + fan(T_c) G_fan) (T_c - T_amb)

This is deliberately richer than the ECU's observer (eq. 4.6: no rotor node,
heat from |w M| instead of losses, no fan): the plant plays the measured
vehicle that the observer is validated against. The time constants are
minutes, so explicit Euler at 10 ms is far inside its stability bound.
"""

from __future__ import annotations

from vehicle_sim.plant.parameters import ThermalParams


class ThermalPlant:
    __slots__ = ("cc", "cr", "cs", "fan_on", "fan_span", "gfan", "grad", "grc", "grs", "gsc", "p")

    def __init__(self, p: ThermalParams) -> None:
        self.p = p
        self.cs = p.stator_heat_capacity_j_per_k
        self.cr = p.rotor_heat_capacity_j_per_k
        self.cc = p.coolant_heat_capacity_j_per_k
        self.gsc = p.stator_to_coolant_w_per_k
        self.grs = p.rotor_to_stator_w_per_k
        self.grc = p.rotor_to_coolant_w_per_k
        self.grad = p.radiator_w_per_k
        self.gfan = p.fan_w_per_k
        self.fan_on = p.fan_on_c
        self.fan_span = p.fan_full_c - p.fan_on_c

    def fan(self, t_cool: float) -> float:
        x = (t_cool - self.fan_on) / self.fan_span
        return 0.0 if x <= 0.0 else (1.0 if x >= 1.0 else x)

    def step(
        self,
        ts_f: float, tr_f: float, ts_r: float, tr_r: float, tc: float, t_amb: float,
        qs_f: float, qr_f: float, qs_r: float, qr_r: float, qc: float, dt: float,
    ) -> tuple[float, float, float, float, float]:
        """Advance (T_stat_f, T_rot_f, T_stat_r, T_rot_r, T_cool) by dt.

        q* are heat flows in W into each node (stator, rotor per motor; qc
        straight into the coolant, i.e. the inverters)."""
        gsc, grs, grc = self.gsc, self.grs, self.grc
        f_sc, r_sc = gsc * (ts_f - tc), gsc * (ts_r - tc)
        f_rs, r_rs = grs * (tr_f - ts_f), grs * (tr_r - ts_r)
        f_rc, r_rc = grc * (tr_f - tc), grc * (tr_r - tc)
        g_out = self.grad + self.gfan * self.fan(tc)
        dts_f = (qs_f - f_sc + f_rs) / self.cs
        dtr_f = (qr_f - f_rs - f_rc) / self.cr
        dts_r = (qs_r - r_sc + r_rs) / self.cs
        dtr_r = (qr_r - r_rs - r_rc) / self.cr
        dtc = (f_sc + r_sc + f_rc + r_rc + qc - g_out * (tc - t_amb)) / self.cc
        return ts_f + dts_f * dt, tr_f + dtr_f * dt, ts_r + dts_r * dt, tr_r + dtr_r * dt, tc + dtc * dt
