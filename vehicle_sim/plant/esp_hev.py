"""ESP-hev brake blending (thesis §2.4, fig. 2.7).

The brake pedal asks for a brake deceleration. ESP-hev lets the motors cover
part of it - all of it up to 1 m/s², a falling share up to 3 m/s², none above
(for stability: a hard stop on the rear axle alone would lock it) - limited
further by the generator envelope, the battery's charge limit and a fade-out at
low speed, where motor braking becomes jerky. The friction brakes cover the
rest, computed from the motors' *actual* torque, so the driver gets the
deceleration asked for whatever the energy manager did with the request.
"""

from __future__ import annotations

from vehicle_sim.plant.battery import interp
from vehicle_sim.plant.parameters import EspHevParams


class EspHev:
    __slots__ = ("a_max", "blend_x", "blend_y", "both", "fade_hi", "fade_lo", "p")

    def __init__(self, p: EspHevParams) -> None:
        self.p = p
        self.a_max = p.max_brake_decel_ms2
        self.blend_x = p.blend_decel_ms2
        self.blend_y = p.blend_regen_ms2
        self.fade_lo = p.fade_out_speed_kmh[0] / 3.6
        self.fade_hi = p.fade_out_speed_kmh[1] / 3.6
        self.both = p.both_motors_recuperate

    def requested_decel(self, brake_pedal_pct: float) -> float:
        b = min(max(brake_pedal_pct, 0.0), 100.0)
        return b * 0.01 * self.a_max

    def regen_share_decel(self, a_req: float) -> float:
        """Deceleration that recuperation may cover, from fig. 2.7 (before limits)."""
        return interp(a_req, self.blend_x, self.blend_y)

    def fade(self, v: float) -> float:
        if v >= self.fade_hi:
            return 1.0
        if v <= self.fade_lo:
            return 0.0
        return (v - self.fade_lo) / (self.fade_hi - self.fade_lo)

    def regen_request(
        self,
        a_req: float,
        v: float,
        mass: float,
        wheel_radius: float,
        ratio: float,
        eta_pt: float,
        omega_motor: float,
        gen_torque_limit: float,
        charge_limit_w: float,
    ) -> float:
        """Total motor torque (<= 0, Nm at the motor shaft) recuperation may apply.

        ``gen_torque_limit`` is the generator envelope of the motors allowed to
        recuperate, summed; ``charge_limit_w`` bounds the mechanical braking
        power so that the electrical power stays within it (the motor's losses
        only make the electrical side smaller)."""
        a_regen = self.regen_share_decel(a_req) * self.fade(v)
        if a_regen <= 0.0:
            return 0.0
        # Wheel force -> motor torque: in recuperation the gear loses on the way
        # back, so M_EM = F r eta_PT / i (eq. 2.7 with the power flowing backwards).
        m = mass * a_regen * wheel_radius * eta_pt / ratio
        if m > gen_torque_limit:
            m = gen_torque_limit
        if omega_motor > 1e-3 and m * omega_motor > charge_limit_w:
            m = charge_limit_w / omega_motor
        return -m if m > 0.0 else 0.0
