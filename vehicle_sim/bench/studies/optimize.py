"""`opener optimize`: one segment of problem 4.3, its solvers and the chapter-3 splits beside them.

Writes ``u_opt.csv`` (per 1 s step: time, speed, demand, the u_f of every
method, the SQP solution's stator and coolant temperatures) and a figure in
the manner of fig. 4.9-4.12 (left: speed and u_f*, right: stator
temperatures), or of fig. 4.8 with ``--hold-temperatures`` (u_f of SQP and of
the chapter-3 table over the speed profile).
"""

from __future__ import annotations

import csv
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vehicle_sim.bench.offline import plotstyle as ps
from vehicle_sim.bench.studies import thermal_opt as to


@dataclass
class OptimizeResult:
    problem: to.Problem
    sqp: to.Solution
    table_u: dict[str, np.ndarray]          # lut, blind, thermal, fifty
    table_wh: dict[str, float]
    dp: to.Solution | None = None
    multistart: to.Solution | None = None
    starts: list[to.Solution] = field(default_factory=list)
    kkt: float = math.nan
    scenario: to.Scenario | None = None
    wall_s: float = 0.0

    def summary(self) -> dict[str, Any]:
        p = self.problem
        d: dict[str, Any] = {
            "cycle": p.cycle, "from_s": p.t_from, "to_s": p.t_from + p.n * p.dt, "steps": p.n, "dt_s": p.dt,
            "init_c": list(p.init), "ambient_c": p.ambient_c, "v_dc": p.v_dc, "hold_temperatures": p.hold,
            "u_max": float(np.max(p.hi)) if p.n else None, "recuperation": "both" if p.both_regen else "rear",
            "declutch": p.declutch,
            "j_kwh": self.sqp.j_kwh, "sqp_iterations": self.sqp.iterations, "sqp_message": self.sqp.message,
            "sqp_wall_s": self.sqp.wall_s, "kkt_residual_wh": self.kkt,
            "lut_kwh": self.table_wh["lut"] / 1000.0, "fifty_kwh": self.table_wh["fifty"] / 1000.0,
            "friction_kwh": p.friction_wh / 1000.0, "wall_s": self.wall_s,
        }
        if abs(self.table_wh["blind"] - self.table_wh["lut"]) > 1e-9:
            d["blind_kwh"] = self.table_wh["blind"] / 1000.0
        if "thermal" in self.table_wh:
            d["thermal_kwh"] = self.table_wh["thermal"] / 1000.0
        if self.dp is not None:
            d["dp_kwh"] = self.dp.j_kwh
            d["dp_method"] = self.dp.method
            d["dp_wall_s"] = self.dp.wall_s
            d["dp_grid"] = self.dp.extra
            d["sqp_gap_to_dp_pct"] = 100.0 * (self.sqp.j_wh - self.dp.j_wh) / self.dp.j_wh
        if self.multistart is not None:
            d["multistart_kwh"] = self.multistart.j_kwh
            d["multistart_starts"] = [{"u0": s.extra.get("u0"), "j_kwh": s.j_kwh, "iterations": s.iterations}
                                      for s in self.starts]
        if self.scenario is not None:
            d["thesis_j_kwh"] = self.scenario.thesis_j_kwh
            d["thesis_figure"] = self.scenario.figure
        return d


def phases(dp: bool = False, multistart: bool = False) -> list[str]:
    """The steps ``optimize`` reports through ``on_phase``, in order."""
    return ["SQP", "the chapter-3 splits"] + (["DP"] if dp else []) + (["multistart SQP"] if multistart else [])


def optimize(prob: to.Problem, mm, u0: float = 0.5, dp: bool = False, multistart: bool = False,
             scenario: to.Scenario | None = None, on_phase=None) -> OptimizeResult:
    """``on_phase(name)``: as each of ``phases(dp, multistart)`` begins (a progress bar)."""
    say = on_phase or (lambda name: None)
    t0 = time.perf_counter()
    say("SQP")
    sqp = to.solve_sqp(prob, u0)
    say("the chapter-3 splits")
    # The chapter-3 splits on the same segment and thermal set-up. "lut": the table read at the
    # set-up's stator temperatures (held, or the model's current ones); "blind": read at 60 °C.
    blind = to.table_split(prob, mm, thermal=False)
    aware = to.table_split(prob, mm, thermal=True)
    fifty = np.clip(np.full(prob.n, 0.5), prob.lo, prob.hi)
    table_u = {"lut": aware, "blind": blind, "fifty": fifty}
    table_wh = {k: prob.energy_wh(u) for k, u in table_u.items()}
    if not prob.hold:
        table_u["thermal"] = aware
        table_wh["thermal"] = table_wh["lut"]
    res = OptimizeResult(prob, sqp, table_u, table_wh, kkt=to.kkt_residual(prob, sqp.u), scenario=scenario)
    if dp:
        say("DP")
        res.dp = to.solve_dp(prob)
    if multistart:
        say("multistart SQP")
        res.multistart, res.starts = to.multistart_sqp(prob)
    res.wall_s = time.perf_counter() - t0
    return res


def write(res: OptimizeResult, out: Path, figures: bool = True) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    p = res.problem
    tf, tr = p.temperatures(res.sqp.u)
    states = to._simulate_states(p, res.sqp.u)
    cols = {"t_s": p.t, "v_kmh": p.v * 3.6, "m_2em_nm": p.m, "n_rpm": p.w * 30 / math.pi,
            "u_f_lo": p.lo, "u_f_hi": p.hi, "u_f_sqp": res.sqp.u, "u_f_lut": res.table_u["lut"],
            "u_f_blind": res.table_u["blind"]}
    if res.dp is not None:
        cols["u_f_dp"] = res.dp.u
    if res.multistart is not None:
        cols["u_f_multistart"] = res.multistart.u
    cols |= {"t_f_stat_c": tf, "t_r_stat_c": tr, "t_cool_c": states[:-1, 2],
             "p_el_w": p.power(res.sqp.u, tf, tr)}
    path = out / "u_opt.csv"
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(list(cols))
        for row in zip(*cols.values()):
            w.writerow([f"{x:.6g}" for x in row])
    files = [path]
    if figures:
        files.append(_figure(res, out / ("fig4_8_sqp_vs_table.png" if p.hold else "fig4_sqp_temperatures.png")))
    return files


def _figure(res: OptimizeResult, path: Path) -> Path:
    import matplotlib  # deferred: matplotlib (with pyplot ~1.6 s to import) only where a figure is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ps.apply(matplotlib)
    p = res.problem
    t = p.t
    if p.hold:
        fig, ax = plt.subplots(figsize=(9, 4.5))
        ax.step(t, res.sqp.u, where="post", label=f"SQP u_f* ({res.sqp.j_kwh:.5f} kWh)")
        ax.step(t, res.table_u["lut"], where="post", ls="--", label=f"chapter-3 table ({res.table_wh['lut'] / 1000:.5f} kWh)")
        if res.dp is not None:
            ax.step(t, res.dp.u, where="post", ls=":", label=f"DP ({res.dp.j_kwh:.5f} kWh)")
        ax.set_ylabel("u_f")
        ax.set_xlabel(f"time in {p.cycle} [s]")
        ax2 = ax.twinx()
        ax2.plot(t, p.v * 3.6, "k:", lw=0.8)
        ax2.set_ylabel("speed [km/h] (dotted)")
        ps.legend_outside(ax, where="below", ncol=3)
        ax.set_title(f"fig. 4.8: SQP against the optimal design, {p.cycle} {p.t_from:g}-{p.t_from + p.n:g} s, "
                     f"temperatures held at {p.init[0]:g} °C, u_f <= {np.max(p.hi):g}", fontsize=10)
        ax.grid(alpha=0.3)
    else:
        tf, tr = p.temperatures(res.sqp.u)
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4.5))
        a1.step(t, res.sqp.u, where="post", label="SQP u_f*")
        if res.dp is not None:
            a1.step(t, res.dp.u, where="post", ls=":", label="DP u_f")
        a1.set_ylim(-0.05, 1.05)
        a1.set_ylabel("u_f")
        a1.set_xlabel(f"time in {p.cycle} [s]")
        ax2 = a1.twinx()
        ax2.plot(t, p.v * 3.6, "k:", lw=0.8)
        ax2.set_ylabel("speed [km/h] (dotted)")
        ps.legend_outside(a1, where="below", ncol=2)
        a1.grid(alpha=0.3)
        front, rear = ps.series_colour(0), ps.series_colour(1)
        a2.plot(t, tf, color=front, label="front stator (SQP)")
        a2.plot(t, tr, color=rear, label="rear stator (SQP)")
        bf, br = p.temperatures(res.table_u["blind"])
        a2.plot(t, bf, color=front, ls="--", lw=0.8, label="front, temperature-blind table")
        a2.plot(t, br, color=rear, ls="--", lw=0.8, label="rear, temperature-blind table")
        a2.set_ylabel("stator temperature [°C]")
        a2.set_xlabel(f"time in {p.cycle} [s]")
        ps.legend_outside(a2, where="below", ncol=2)
        a2.grid(alpha=0.3)
        fig.suptitle(f"{p.cycle} {p.t_from:g}-{p.t_from + p.n:g} s, initial [T_f,stat, T_r,stat, T_cool, T_f,rot, T_r,rot] = "
                     f"{list(p.init)} °C{', front declutched at u_f = 0' if p.declutch else ''}\nJ* (SQP) "
                     f"{res.sqp.j_kwh:.4f} kWh" + (f", DP {res.dp.j_kwh:.4f}" if res.dp is not None else "")
                     + f", temperature-blind table {res.table_wh['blind'] / 1000:.4f}", fontsize=10)
    fig.tight_layout()
    return ps.save(fig, path)


def text(res: OptimizeResult) -> str:
    d = res.summary()
    lines = [f"opener optimize: {d['cycle']} {d['from_s']:g}-{d['to_s']:g} s, {d['steps']} steps of {d['dt_s']:g} s, "
             f"{'temperatures held' if d['hold_temperatures'] else 'thermal model eq. 4.6'}, recuperation {d['recuperation']}, "
             f"{'front declutched at u_f = 0' if d['declutch'] else 'both clutches closed (§4.5.2)'}",
             f"  J* (SQP)           {d['j_kwh']:.5f} kWh   ({d['sqp_iterations']} iterations, {d['sqp_wall_s']:.1f} s; "
             f"KKT residual {d['kkt_residual_wh']:.2e} Wh)",
             f"  chapter-3 table    {d['lut_kwh']:.5f} kWh   ({100 * (d['lut_kwh'] / d['j_kwh'] - 1):+.2f} % vs SQP)"]
    if "blind_kwh" in d:
        lines.append(f"  temperature-blind  {d['blind_kwh']:.5f} kWh   ({100 * (d['blind_kwh'] / d['j_kwh'] - 1):+.2f} %; "
                     "the table read at 60 °C)")
    lines.append(f"  constant 50:50     {d['fifty_kwh']:.5f} kWh   ({100 * (d['fifty_kwh'] / d['j_kwh'] - 1):+.2f} %)")
    if "dp_kwh" in d:
        g = d["dp_grid"]
        lines.append(f"  DP optimum         {d['dp_kwh']:.5f} kWh   ({d['dp_method']}, {d['dp_wall_s']:.1f} s; SQP's gap "
                     f"{d['sqp_gap_to_dp_pct']:+.4f} %; grid u_f step {g['du']:g}, T grid {g['grid']}, "
                     f"interpolation gap {g['interpolation_gap_wh']:.4f} Wh, quantisation bound {g['quantisation_bound_wh']:.4f} Wh)")
    if "multistart_kwh" in d:
        lines.append(f"  multi-start SQP    {d['multistart_kwh']:.5f} kWh   (best of {len(d['multistart_starts'])} starts: "
                     + ", ".join(f"{s['j_kwh']:.5f}" for s in d["multistart_starts"]) + ")")
    if "thesis_j_kwh" in d:
        lines.append(f"  thesis (fig. {d['thesis_figure']}) J* {d['thesis_j_kwh']:.3f} kWh on its own cycle and model")
    return "\n".join(lines)
