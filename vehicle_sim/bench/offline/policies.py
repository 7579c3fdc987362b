"""Reference torque-split policies for validating the plant (bench-side oracles).

These are test oracles, not ECU strategies (those live in firmware_py):

* ``FiftyFifty`` - BM5, the original vehicle: u_f = 0.5 always, front clutch
  always closed (also while braking, when only the rear recuperates).
* ``Oracle`` - the thesis's BM1 idea evaluated on the plant itself: at every
  step, the u_f in {0, 0.05, ..., 0.5} that minimises the true electrical
  power of both motors for the current torque demand, speed, temperatures and
  V_DC (eq. 3.4), by brute force over the grid. u_f = 0 decouples the front
  motor, so it costs nothing. It is greedy: it knows nothing of the
  synchronisation a later switch will cost.
"""

from __future__ import annotations

from vehicle_sim.plant.model import Plant, Sensors

U_GRID = tuple(round(0.05 * i, 2) for i in range(11))  # 0, 0.05, ..., 0.5 (thesis §3.1)


class FiftyFifty:
    name = "fifty"

    def __init__(self, plant: Plant) -> None:
        self.plant = plant

    def split(self, m_demand: float, s: Sensors) -> float:
        return 0.5


class Oracle:
    name = "oracle"

    def __init__(self, plant: Plant, grid: tuple[float, ...] = U_GRID) -> None:
        self.plant = plant
        self.motor = plant.motor
        self.grid = grid
        self.both_regen = plant.both_regen

    def split(self, m_demand: float, s: Sensors) -> float:
        if m_demand == 0.0 or (m_demand < 0.0 and not self.both_regen):
            return 0.0
        return best_split(self.motor, m_demand, s.w_rear, s.t_stat_f, s.t_rot_f,
                          s.t_stat_r, s.t_rot_r, s.v_dc, self.grid)


def best_split(motor, m_total: float, w: float, tsf: float, trf: float, tsr: float, trr: float,
               v_dc: float, grid: tuple[float, ...] = U_GRID) -> float:
    """argmin over the grid of P_el,front(u M) + P_el,rear((1-u) M); u = 0 leaves the
    front motor decoupled (no power). Candidates outside either envelope are skipped;
    if none fits, the most even split wins."""
    m_max_f = motor.max_torque(w, v_dc, trf)
    m_max_r = m_max_f if trr == trf else motor.max_torque(w, v_dc, trr)
    best_u, best_p = None, 0.0
    for u in grid:
        mf = u * m_total
        mr = m_total - mf
        if abs(mf) > m_max_f + 1e-9 or abs(mr) > m_max_r + 1e-9:
            continue
        p = mr * w + motor.loss(mr, w, tsr, trr, v_dc)
        if u > 0.0:
            p += mf * w + motor.loss(mf, w, tsf, trf, v_dc)
        if best_u is None or p < best_p - 1e-9:
            best_u, best_p = u, p
    return grid[-1] if best_u is None else best_u


POLICIES = {"fifty": FiftyFifty, "oracle": Oracle}
