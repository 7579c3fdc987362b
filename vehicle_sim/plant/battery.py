"""Traction battery: open-circuit voltage over SOC plus an internal resistance.

    V_DC = OCV(SOC) - R I,    P = V_DC I   =>   I = (OCV - sqrt(OCV² - 4 R P)) / (2 R)

SOC counts charge (Ah), so the I²R loss shows up in ΔSOC as extra current for
the same terminal power, as it does in a real pack.
"""

from __future__ import annotations

import bisect
import itertools
import math

from vehicle_sim.plant.parameters import BatteryParams


def interp(x: float, xs: tuple[float, ...], ys: tuple[float, ...]) -> float:
    """Piecewise-linear interpolation, clamped at the ends (scalar, no numpy)."""
    if x <= xs[0]:
        return ys[0]
    if x >= xs[-1]:
        return ys[-1]
    j = bisect.bisect_right(xs, x)
    x0, x1 = xs[j - 1], xs[j]
    return ys[j - 1] + (ys[j] - ys[j - 1]) * (x - x0) / (x1 - x0)


class Battery:
    __slots__ = ("_chg_at", "_dis_at", "aux_w", "chg_w", "dis_w", "lim_soc", "ocv_soc", "ocv_v", "p", "q_as", "r")

    def __init__(self, p: BatteryParams) -> None:
        self.p = p
        self.r = p.internal_resistance_ohm
        self.q_as = p.capacity_ah * 3600.0
        self.ocv_soc = p.ocv_soc
        self.ocv_v = tuple(v * p.cells_in_series for v in p.ocv_cell_v)
        self.lim_soc = p.limit_soc
        self.dis_w = p.discharge_limit_w
        self.chg_w = p.charge_limit_w
        self.aux_w = p.auxiliary_power_w
        # The limits at the last SOC asked: a step asks for them at its start and its end, ESP-hev
        # at the start again, and the next step starts where this one ended (4-6 lookups a tick, 1 new).
        self._dis_at = (math.nan, 0.0)
        self._chg_at = (math.nan, 0.0)

    def ocv(self, soc: float) -> float:
        return interp(soc, self.ocv_soc, self.ocv_v)

    def discharge_limit(self, soc: float) -> float:
        at, w = self._dis_at
        if soc != at:
            w = interp(soc, self.lim_soc, self.dis_w)
            self._dis_at = (soc, w)
        return w

    def charge_limit(self, soc: float) -> float:
        at, w = self._chg_at
        if soc != at:
            w = interp(soc, self.lim_soc, self.chg_w)
            self._chg_at = (soc, w)
        return w

    def current(self, ocv: float, power_w: float) -> tuple[float, bool]:
        """Current for a terminal power; (I, saturated). Saturated means the
        pack cannot deliver that power at all (beyond OCV²/4R): it delivers its
        maximum instead, and the caller flags it."""
        disc = ocv * ocv - 4.0 * self.r * power_w
        if disc < 0.0:
            return ocv / (2.0 * self.r), True
        return (ocv - math.sqrt(disc)) / (2.0 * self.r), False

    def energy_between(self, soc_low: float, soc_high: float) -> float:
        """∫ OCV dQ from soc_low to soc_high in J (exact for the piecewise-linear OCV).

        An independent way to the battery's energy: from the SOC alone, not
        from the step-by-step power integral."""
        sign = 1.0
        if soc_low > soc_high:
            soc_low, soc_high, sign = soc_high, soc_low, -1.0
        xs = [soc_low] + [x for x in self.ocv_soc if soc_low < x < soc_high] + [soc_high]
        e = 0.0
        for a, b in itertools.pairwise(xs):
            e += 0.5 * (self.ocv(a) + self.ocv(b)) * (b - a)
        return sign * e * self.q_as

    def nominal_energy_wh(self) -> float:
        """∫ OCV dQ over SOC 0..1: the pack's energy content (trapezoid)."""
        e = 0.0
        for (s0, v0), (s1, v1) in zip(zip(self.ocv_soc, self.ocv_v), zip(self.ocv_soc[1:], self.ocv_v[1:])):
            e += 0.5 * (v0 + v1) * (s1 - s0)
        return e * self.p.capacity_ah
