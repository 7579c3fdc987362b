"""Permanent-magnet synchronous machine with inverter: envelope and losses.

The thesis treats the machine as a black box eta = f(M, omega, T_rot, T_stat, V_DC)
(eq. 2.8). Here that box is a control-oriented physical loss model, so that each
input acts for a reason:

* magnet temperature T_rot weakens the flux (remanence ~ -0.1 %/K): the same
  torque needs more q-current, and the back-EMF is lower, so field weakening
  starts later;
* stator temperature T_stat raises the copper resistance (+0.393 %/K);
* V_DC sets where field weakening starts and how much power the inverter can
  deliver, and scales the inverter's switching losses;
* speed drives iron (hysteresis + eddy) and mechanical (friction + windage)
  losses, which a coupled motor pays even at zero torque. A decoupled motor
  with its inverter off pays only iron + mechanical losses, out of its own
  kinetic energy, and spins down;
* iron loss follows the d-axis air-gap flux psi_d = psi_m(T_rot) + L_d I_d, not
  the magnet's: in field weakening the inverter's voltage limit holds
  w psi_d at the value it had at w_fw, so psi_d falls as 1/w and a hotter
  (weaker) magnet needs less I_d for the same psi_d. The q-axis flux L_q I_q is
  left out: neither the thesis nor a datasheet gives L_q, and k_h, k_e are fitted
  (scripts/calibrate_plant.py) on the cycles' part load, so they carry its mean share;
* the inverter's phase current is limited to I_max: a hot magnet needs more
  I_q per Nm, so above the temperature where k_t phi I_max = M_peak the peak
  torque falls with it.

    I_q   = |M| / (k_t * phi),            phi = 1 + a_Br (T_rot - 20 °C)
    w_fw  = w_0 * (V_DC / V_nom) / phi * (1 - c_fw |M| / M_peak)
    I_d   = I_ch phi (1 - w_fw / w)       above w_fw, else 0   (I_ch = psi_m0 / L_d)
    r     = psi_d / psi_m0 = phi min(1, w_fw / w)
    P_cu  = 3 R_20 (1 + a_Cu (T_stat - 20 °C)) (I_q² + I_d²)
    P_fe  = (k_h w + k_e w²) r²
    P_m   = k_f w + k_w w³
    P_inv = C_0 + k_sw (V_DC / V_nom) I + 3 R_inv I²,   I = sqrt(I_q² + I_d²)

The torque limit is the envelope of fig. 2.5 and, below it, the largest M with
sqrt(I_q(M)² + I_d(M)²) <= I_max (closed form: I_q and I_d are linear in M).

Electrical power follows the efficiency-map convention P_el = M w + P_loss,
so eq. 3.2/3.3 give eta in motor and generator mode.

All functions are scalar and use ``math`` only: they run at every 10 ms step,
several times per step for the oracle, where numpy's per-call overhead would
cost more than the arithmetic.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from dbc.common.units import RPM
from vehicle_sim.plant.parameters import PMSMParams

T_REF_C = 20.0

# loss_array's arguments: arrays (broadcast against each other) or plain numbers
Floats = npt.NDArray[np.float64] | float


class PMSM:
    """One PMSM + inverter. Stateless: temperatures and voltage are inputs."""

    __slots__ = (
        "_a_br",
        "_a_cu",
        "_c0",
        "_cfw",
        "_ich",
        "_imax",
        "_ke",
        "_kf",
        "_kh",
        "_ksw",
        "_kt",
        "_kw",
        "_r3",
        "_rinv3",
        "_w0",
        "inertia",
        "m_peak",
        "p",
        "p_rated",
        "rotor_share",
        "v_nom",
        "w_max",
        "w_taper",
    )

    def __init__(self, p: PMSMParams, current_limit: bool = True) -> None:
        """``current_limit=False``: the envelope of fig. 2.5 alone, as the thesis's black box
        (eq. 2.8) has it; the inverter's I_max then never binds."""
        self.p = p
        self.m_peak = p.peak_torque_nm
        self.p_rated = p.rated_power_w
        self.v_nom = p.nominal_dc_voltage_v
        self.w_max = p.max_speed_rpm * RPM
        self.w_taper = p.taper_start_rpm * RPM
        self.inertia = p.rotor_inertia_kgm2
        self._kt = p.torque_constant_nm_per_a
        self._a_br = p.remanence_coeff_per_k
        self._r3 = 3.0 * p.phase_resistance_ohm
        self._a_cu = p.copper_coeff_per_k
        self._w0 = p.no_load_fw_speed_rad_s
        self._cfw = p.fw_torque_factor / p.peak_torque_nm
        self._ich = p.fw_characteristic_current_a
        self._kh = p.hysteresis_loss_w_per_rad_s
        self._ke = p.eddy_loss_w_per_rad2_s2
        self._kf = p.friction_loss_w_per_rad_s
        self._kw = p.windage_loss_w_per_rad3_s3
        self._c0 = p.inverter_standby_w
        self._ksw = p.inverter_switching_w_per_a / p.nominal_dc_voltage_v
        self._rinv3 = 3.0 * p.inverter_resistance_ohm
        self.rotor_share = p.iron_loss_rotor_share
        self._imax = p.inverter_current_limit_a if current_limit else math.inf

    # -- envelope (fig. 2.5) ------------------------------------------------
    def max_power(self, v_dc: float) -> float:
        """Power limit: the inverter's voltage limit caps power below V_nom."""
        if v_dc >= self.v_nom:
            return self.p_rated
        return self.p_rated * max(v_dc, 0.0) / self.v_nom

    def corner_speed(self, v_dc: float) -> float:
        return self.max_power(v_dc) / self.m_peak

    def max_torque(self, omega: float, v_dc: float, t_rot: float) -> float:
        """Torque limit magnitude, the same in motor and generator mode: the envelope
        of fig. 2.5 at V_DC, and the inverter's current limit at magnet temperature t_rot."""
        w = omega if omega >= 0.0 else -omega
        if w >= self.w_max:
            return 0.0
        p_max = self.p_rated if v_dc >= self.v_nom else self.p_rated * max(v_dc, 0.0) / self.v_nom
        m = self.m_peak if w * self.m_peak <= p_max else p_max / w
        if w > self.w_taper:
            m *= (self.w_max - w) / (self.w_max - self.w_taper)
        phi = 1.0 + self._a_br * (t_rot - T_REF_C)
        kt_phi = self._kt * phi
        w_v = self._w0 * (v_dc / self.v_nom)          # phi * w_fw at zero torque
        iq = m / kt_phi
        w_fw = w_v / phi * (1.0 - self._cfw * m)
        id_ = self._ich * phi * (1.0 - w_fw / w) if w > w_fw and w > 0.0 else 0.0
        imax = self._imax
        if iq * iq + id_ * id_ <= imax * imax:
            return m
        # The current grows with M (I_q always, I_d in field weakening), so the
        # limit is the one M on the circle I = I_max: first try I_d = 0.
        m_i = kt_phi * imax
        if w <= w_v / phi * (1.0 - self._cfw * m_i):
            return m_i if m_i < m else m
        # In field weakening at M: I_d = a + b M, I_q = c M; (c M)² + (a + b M)² = I_max².
        a = self._ich * (phi - w_v / w)
        b = self._ich * w_v * self._cfw / w
        c = 1.0 / kt_phi
        if a >= imax:  # holding the speed alone takes all the current
            return 0.0
        q = c * c + b * b
        m_i = (-a * b + math.sqrt(a * a * b * b - q * (a * a - imax * imax))) / q
        return m_i if m_i < m else m

    # -- losses ---------------------------------------------------------------
    def losses(self, torque: float, omega: float, t_stat: float, t_rot: float, v_dc: float) -> tuple[float, float, float, float]:
        """(copper, iron, mechanical, inverter) losses in W of an energised motor."""
        w = omega if omega >= 0.0 else -omega
        m = torque if torque >= 0.0 else -torque
        phi = 1.0 + self._a_br * (t_rot - T_REF_C)
        iq = m / (self._kt * phi)
        w_fw = self._w0 * (v_dc / self.v_nom) / phi * (1.0 - self._cfw * m)
        if w > w_fw and w > 0.0:  # (w_fw < 0 only beyond 2x any envelope's torque)
            id_ = self._ich * phi * (1.0 - w_fw / w)
            r = phi * w_fw / w
        else:
            id_ = 0.0
            r = phi
        i2 = iq * iq + id_ * id_
        p_cu = self._r3 * (1.0 + self._a_cu * (t_stat - T_REF_C)) * i2
        p_fe = (self._kh + self._ke * w) * w * r * r
        p_m = (self._kf + self._kw * w * w) * w
        p_inv = self._c0 + self._ksw * v_dc * math.sqrt(i2) + self._rinv3 * i2
        return p_cu, p_fe, p_m, p_inv

    def loss_array(self, torque: Floats, omega: Floats, t_stat: Floats, t_rot: Floats, v_dc: Floats) -> npt.NDArray[np.float64]:
        """``loss`` over numpy arrays (broadcast): the optimiser of ch. 4 evaluates thousands at once.
        The same formulas as ``losses``; a test holds the two equal."""
        w = np.abs(omega)
        m = np.abs(torque)
        phi = 1.0 + self._a_br * (np.asarray(t_rot, dtype=float) - T_REF_C)
        iq = m / (self._kt * phi)
        w_fw = self._w0 * (v_dc / self.v_nom) / phi * (1.0 - self._cfw * m)
        fw = w > w_fw
        ratio = np.where(fw, w_fw / np.where(w > 0.0, w, 1.0), 1.0)
        id_ = np.where(fw, self._ich * phi * (1.0 - ratio), 0.0)
        r = phi * ratio
        i2 = iq * iq + id_ * id_
        p_cu = self._r3 * (1.0 + self._a_cu * (t_stat - T_REF_C)) * i2
        p_fe = (self._kh + self._ke * w) * w * r * r
        p_m = (self._kf + self._kw * w * w) * w
        p_inv = self._c0 + self._ksw * v_dc * np.sqrt(i2) + self._rinv3 * i2
        # numpy's stubs type the arithmetic above as Any (np.abs of an array or a number is an array of dtype Any)
        loss: npt.NDArray[np.float64] = p_cu + p_fe + p_m + p_inv
        return loss

    def copper_loss_per_k_array(self, torque: Floats, omega: Floats, t_rot: Floats, v_dc: Floats) -> npt.NDArray[np.float64]:
        """∂loss/∂T_stat (W/K): only the winding resistance depends on the stator temperature."""
        return self.loss_array(torque, omega, T_REF_C + 1.0, t_rot, v_dc) - self.loss_array(torque, omega, T_REF_C, t_rot, v_dc)

    def loss(self, torque: float, omega: float, t_stat: float, t_rot: float, v_dc: float) -> float:
        a, b, c, d = self.losses(torque, omega, t_stat, t_rot, v_dc)
        return a + b + c + d

    def electric_power(self, torque: float, omega: float, t_stat: float, t_rot: float, v_dc: float) -> float:
        """DC power drawn by the inverter (negative when recuperating)."""
        return torque * omega + self.loss(torque, omega, t_stat, t_rot, v_dc)

    def efficiency(self, torque: float, omega: float, t_stat: float, t_rot: float, v_dc: float) -> float:
        """eta per eq. 3.2 (motor) / 3.3 (generator); 0 where no power flows usefully."""
        p_mech = torque * omega
        p_el = p_mech + self.loss(torque, omega, t_stat, t_rot, v_dc)
        if p_mech > 0.0:
            return p_mech / p_el
        if p_mech < 0.0 and p_el < 0.0:
            return p_el / p_mech
        return 0.0

    def drag_torque(self, omega: float, t_rot: float) -> float:
        """Braking torque on a spinning, de-energised rotor (iron + mechanical)."""
        w = omega if omega >= 0.0 else -omega
        phi = 1.0 + self._a_br * (t_rot - T_REF_C)
        return (self._kh + self._ke * w) * phi * phi + self._kf + self._kw * w * w

    def drag_losses(self, omega: float, t_rot: float) -> tuple[float, float]:
        """(iron, mechanical) losses in W of a de-energised spinning rotor."""
        w = omega if omega >= 0.0 else -omega
        phi = 1.0 + self._a_br * (t_rot - T_REF_C)
        return (self._kh + self._ke * w) * w * phi * phi, (self._kf + self._kw * w * w) * w
