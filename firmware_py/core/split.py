"""Torque-split strategies of thesis ch. 3: lookup, threshold line, hysteresis.

Every strategy is ``decide(...) -> (u_f, state)``: a pure function of the
operating point, the time and an explicit ``SplitState``; it never reads a
clock. Modes: one motor (u_f = 0: rear only, front decoupled), two motors
(u_f = 0.5 in the suboptimal family; the table's value in the optimal design).

* optimal (BM1): u_f,opt(M_2EM, n, V_DC, T_stat,f, T_stat,r) from the table,
  nearest grid point, read at 60 °C for the chapter-3 designs as the thesis does;
* suboptimal (BM2): two motors iff M_2EM >= M_threshold(n);
* time hysteresis (BM6-BM12, fig. 3.4): the suboptimal decision, but no switch
  sooner than ΔT after the previous one;
* threshold hysteresis (BM13-BM20, fig. 3.5, eq. 3.6/3.7): switch up above
  f(n) = -(α-β)/n_max n + M_thr(n) + α, down below
  g(n) = (α-β)/n_max n + M_thr(n) - α, never inside the band;
* threshold + time (BM13T, thesis §3.4): both;
* predictive (PRED2/4/6, §3.3): the suboptimal decision, but a requested
  change is first put to the switch predictor; δ_p < 0.5 (the driver will be
  back within N) keeps the mode. Either way the decision stands for N, the
  interval the prediction was about (the thesis's min ΔT = N);
* thermal (THERMAL, the thesis's future work, ch. 4/6): the optimal table
  read at the observer's stator temperatures instead of 60 °C; where the rear
  is the hotter motor the table is read mirrored, so in two-motor mode the
  cooler front takes the larger share;
* constant (BM3-BM5).

Feasibility comes before comfort: when one motor cannot deliver the demand
(``single_limit``, the rear's limit now), two motors are used whatever the
band or the dwell time says, and a table entry that would overload either
motor is replaced by the nearest feasible split.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable
from dataclasses import dataclass

from firmware_py.core.calibration import Design
from firmware_py.core.motor_map import MotorMap, SplitTable
from firmware_py.core.predictor import features

# predict(features, now, to_two) -> δ_p: the switch predictor a predictive design asks
Predict = Callable[[tuple[float, ...], float, bool], float]

THESIS_TABLE_TEMPERATURE_C = 60.0


@dataclass(slots=True)
class SplitState:
    two_motor: bool = False
    last_switch_t: float = -math.inf
    u_f: float = math.nan     # nothing decided yet: the first decision is not a switch
    switches: int = 0
    # predictive design only: the operating point one step back (i), and the last prediction
    prev_pedal: float = 0.0
    prev_torque: float = 0.0
    prev_speed: float = 0.0
    hold_until: float = -math.inf
    predictions: int = 0
    suppressed: int = 0


def _nearest(axis: list[float], x: float) -> int:
    j = bisect.bisect_left(axis, x)
    if j <= 0:
        return 0
    if j >= len(axis):
        return len(axis) - 1
    return j if axis[j] - x < x - axis[j - 1] else j - 1


def lookup(table: SplitTable, torque: float, speed_rpm: float, v_dc: float, t_f: float, t_r: float) -> float:
    """u_f,opt at the nearest grid point (u_f is a decision, not a quantity to interpolate)."""
    a = table.axes_lists
    return float(table.u_f[_nearest(a[0], torque), _nearest(a[1], speed_rpm), _nearest(a[2], v_dc),
                           _nearest(a[3], t_f), _nearest(a[4], t_r)])


def thermal_lookup(mm: MotorMap, torque: float, speed_rpm: float, v_dc: float, t_f: float, t_r: float,
                   both_regen: bool) -> float:
    """u_f,opt at these stator temperatures. The table holds u_f <= 0.5 (the front's share never the
    larger: at equal temperatures the motors are alike); with the rear hotter it is read with the
    temperatures swapped and the shares exchanged (1 - u) in two-motor mode."""
    if torque >= 0.0:
        table = mm.traction
    elif both_regen:
        table = mm.recuperation
    else:
        return 0.0  # only the rear recuperates: keep the front decoupled
    if t_r > t_f:
        u = lookup(table, torque, speed_rpm, v_dc, t_r, t_f)
        return 1.0 - u if u > 0.0 else 0.0
    return lookup(table, torque, speed_rpm, v_dc, t_f, t_r)


def threshold_torque(mm: MotorMap, speed_rpm: float) -> float:
    """M_threshold(n) of the suboptimal design, linear between its points."""
    # Plain-Python interpolation on lists: cheaper than np.interp for one scalar.
    xl, yl = mm.threshold_lists
    if speed_rpm <= xl[0]:
        return yl[0]
    if speed_rpm >= xl[-1]:
        return yl[-1]
    j = bisect.bisect_right(xl, speed_rpm)
    x0, x1 = xl[j - 1], xl[j]
    return yl[j - 1] + (yl[j] - yl[j - 1]) * (speed_rpm - x0) / (x1 - x0)


def hysteresis_bounds(m_thr: float, speed_rpm: float, alpha: float, beta: float, n_max: float) -> tuple[float, float]:
    """(upper f, lower g) of eq. 3.6/3.7 at this speed (n_min = 0)."""
    slope = (alpha - beta) / n_max
    return -slope * speed_rpm + m_thr + alpha, slope * speed_rpm + m_thr - alpha


def decide(design: Design, mm: MotorMap, st: SplitState, torque: float, speed_rpm: float, v_dc: float,
           t_f: float, t_r: float, now: float, both_regen: bool = False,
           single_limit: float = math.inf, pedal: float = 0.0, grade: float = 0.0,
           predict: Predict | None = None) -> tuple[float, SplitState]:
    """u_f for this step and the next state. ``torque`` is the total demand M_2EM;
    ``single_limit`` the most one motor can take now (Nm). The predictive design
    also needs the accelerator ``pedal`` (%), the road ``grade`` (%) and
    ``predict(features, now, to_two) -> δ_p``."""
    kind = design.kind
    if kind == "predictive":
        return _decide_predictive(design, mm, st, torque, speed_rpm, now, single_limit, pedal, grade, predict)
    if kind == "constant":
        u = design.u_f
        two = u > 0.0
        return _emit(st, u, two, now)
    if kind in ("optimal", "thermal"):
        # BM1 reads the table where the thesis does (60 °C); THERMAL where the observer says the stators are.
        if kind == "optimal":
            t_f = t_r = THESIS_TABLE_TEMPERATURE_C
        u = thermal_lookup(mm, torque, speed_rpm, v_dc, t_f, t_r, both_regen)
        m = abs(torque)
        if (u == 0.0 and m > single_limit) or (u > 0.0 and max(u, 1.0 - u) * m > single_limit):
            u = feasible_split(mm.uf_grid, m, single_limit)
        return _emit(st, u, u > 0.0, now)

    m_thr = threshold_torque(mm, speed_rpm)
    two = st.two_motor
    if kind in ("suboptimal", "time"):
        want = torque >= m_thr
    else:  # threshold, threshold_time
        f, g = hysteresis_bounds(m_thr, speed_rpm, design.alpha_nm, design.beta_nm, mm.envelope.max_speed_rpm)
        if not two and torque > f:
            want = True
        elif two and torque < g:
            want = False
        else:
            want = two
    if want != two and kind in ("time", "threshold_time") and now - st.last_switch_t < design.dt_s - 1e-9:
        want = two  # too soon after the last switch
    if torque > single_limit:
        want = True  # one motor cannot deliver it
    return _emit(st, 0.5 if want else 0.0, want, now)


def _decide_predictive(design: Design, mm: MotorMap, st: SplitState, torque: float, speed_rpm: float,
                       now: float, single_limit: float, pedal: float, grade: float,
                       predict: Predict | None) -> tuple[float, SplitState]:
    two = st.two_motor
    want = torque >= threshold_torque(mm, speed_rpm)
    hold, n_pred, n_supp = st.hold_until, st.predictions, st.suppressed
    if want != two and st.u_f == st.u_f:  # a change requested (the first step decides, it does not switch)
        if now < hold - 1e-9:
            want = two  # the last decision was about this interval: it stands
        else:
            d = 1.0 if predict is None else predict(
                features(pedal, torque, speed_rpm, grade, st.prev_pedal, st.prev_torque, st.prev_speed), now, want)
            n_pred += 1
            if d < 0.5:
                want, n_supp = two, n_supp + 1
            hold = now + design.horizon_s
    if torque > single_limit:
        want = True  # one motor cannot deliver it
    u = 0.5 if want else 0.0
    if st.u_f != st.u_f:
        last, n_sw = -math.inf, 0
    elif u != st.u_f:
        last, n_sw = now, st.switches + 1
    else:
        last, n_sw = st.last_switch_t, st.switches
    return u, SplitState(want, last, u, n_sw, pedal, torque, speed_rpm, hold, n_pred, n_supp)


def feasible_split(grid: tuple[float, ...], m: float, single_limit: float) -> float:
    """Smallest grid u_f > 0 that keeps both motors inside ``single_limit`` (0.5 if none does)."""
    for u in grid:
        if u > 0.0 and u * m <= single_limit + 1e-9 and (1.0 - u) * m <= single_limit + 1e-9:
            return u
    return 0.5


def _emit(st: SplitState, u: float, two: bool, now: float) -> tuple[float, SplitState]:
    if st.u_f != st.u_f:  # NaN: first step
        return u, SplitState(two, -math.inf, u, 0)
    if u != st.u_f:
        return u, SplitState(two, now, u, st.switches + 1)
    if two != st.two_motor:
        return u, SplitState(two, st.last_switch_t, u, st.switches)
    return u, st
