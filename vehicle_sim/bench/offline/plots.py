"""Plots of the plant in the manner of the thesis's figures (PNG, matplotlib Agg)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from dbc.common.units import RPM  # noqa: E402
from vehicle_sim.bench.offline import plotstyle as ps  # noqa: E402
from vehicle_sim.bench.offline.policies import U_GRID, best_split  # noqa: E402
from vehicle_sim.driving.cycles import list_cycles  # noqa: E402
from vehicle_sim.plant.parameters import PlantParams  # noqa: E402
from vehicle_sim.plant.pmsm import PMSM  # noqa: E402


def efficiency_map(params: PlantParams, path: Path, t_stat: float = 60.0, t_rot: float = 60.0,
                   v_dc: float = 305.0, v_low: float = 260.0) -> Path:
    """Fig. 2.5: efficiency over speed and torque, motor and generator mode, with the envelope."""
    m = PMSM(params.pmsm)
    n = np.linspace(10, params.pmsm.max_speed_rpm, 240)
    tq = np.linspace(-params.pmsm.peak_torque_nm, params.pmsm.peak_torque_nm, 241)
    eta = np.full((tq.size, n.size), np.nan)
    for j, rpm in enumerate(n):
        w = rpm * RPM
        lim = m.max_torque(w, v_dc, t_rot)
        for i, q in enumerate(tq):
            if abs(q) <= lim and abs(q) > 0.5:
                eta[i, j] = m.efficiency(q, w, t_stat, t_rot, v_dc) * 100
    fig, ax = plt.subplots(figsize=(8, 6))
    levels = [70, 75, 80, 85, 88, 90, 92, 93, 94, 95, 96, 97]
    cf = ax.contourf(n, tq, eta, levels=[60] + levels + [100], cmap="viridis")
    cs = ax.contour(n, tq, eta, levels=levels, colors="k", linewidths=0.5)
    ax.clabel(cs, fmt="%g", fontsize=7)
    for v, style in ((v_dc, "-"), (v_low, "--")):
        env = np.array([m.max_torque(rpm * RPM, v, t_rot) for rpm in n])
        ax.plot(n, env, style, color=ps.series_colour(3), lw=1.5, label=f"envelope at V_DC = {v:g} V")
        ax.plot(n, -env, style, color=ps.series_colour(3), lw=1.5)
    ax.axhline(0, color="k", lw=0.5)
    fig.colorbar(cf, ax=ax, label="efficiency η [%] (eq. 3.2 motor, 3.3 generator)")
    ax.set_xlabel(ps.label("motor speed n", "rpm"))
    ax.set_ylabel(ps.label("torque M", "Nm"))
    ax.set_title(f"PMSM + inverter efficiency, T_stat = T_rot = {t_stat:g} °C, V_DC = {v_dc:g} V (cf. thesis fig. 2.5)")
    ps.legend_outside(ax, where="below", ncol=2)
    fig.tight_layout()
    return ps.save(fig, path, dpi=120)


def cycle_traces(path: Path) -> Path:
    """Fig. C.1: the speed traces of every shipped cycle (grade where present)."""
    cycles = list_cycles()
    fig, axes = plt.subplots(len(cycles), 1, figsize=(10, 2.0 * len(cycles)))
    for ax, c in zip(axes, cycles):
        ax.plot(c.time_s, c.speed_kmh, lw=0.8, color=ps.series_colour(0))
        ax.set_ylabel(ps.label("speed", "km/h"))
        title = f"{c.name}: {c.duration_s:.0f} s, {c.distance_km:.2f} km"
        if c.stand_in_for:
            title += f" (stand-in for {c.stand_in_for})"
            ax2 = ax.twinx()
            ax2.plot(c.time_s, c.grade_pct, color=ps.series_colour(1), lw=0.6)
            ax2.set_ylabel(ps.label("grade", "%"), color=ps.series_colour(1))
        ax.set_title(title, fontsize=9, loc="left")
        ax.set_xlim(0, c.time_s[-1])
    axes[-1].set_xlabel(ps.label("time", "s"))
    fig.tight_layout()
    return ps.save(fig, path, dpi=100)


def oracle_split_map(params: PlantParams, path: Path, t: float = 60.0, v_dc: float = 305.0,
                     grid=U_GRID) -> Path:
    """Fig. 3.1: the oracle's optimal u_f over total torque and speed, with the threshold line."""
    m = PMSM(params.pmsm)
    n = np.linspace(100, params.pmsm.max_speed_rpm - 100, 120)
    tq = np.linspace(1, 2 * params.pmsm.peak_torque_nm, 140)
    uf = np.full((tq.size, n.size), np.nan)
    thr = np.full(n.size, np.nan)
    for j, rpm in enumerate(n):
        w = rpm * RPM
        lim2 = 2 * m.max_torque(w, v_dc, t)
        for i, q in enumerate(tq):
            if q <= lim2:
                uf[i, j] = best_split(m, q, w, t, t, t, t, v_dc, grid)
        col = uf[:, j]
        on = np.nonzero(col > 0)[0]
        if on.size:
            thr[j] = tq[on[0]]
    fig, ax = plt.subplots(figsize=(8, 6))
    pc = ax.pcolormesh(n, tq, uf, shading="auto", cmap="viridis", vmin=0, vmax=0.5)
    ax.plot(n, thr, "-", color=ps.series_colour(3), lw=2, label="threshold line M_threshold(ω)")
    env = [2 * m.max_torque(r * RPM, v_dc, t) for r in n]
    ax.plot(n, env, "-", color=ps.REFERENCE, lw=1, label="2-motor envelope")
    fig.colorbar(pc, ax=ax, label="u_f,opt")
    ax.set_xlabel(ps.label("motor speed n", "rpm"))
    ax.set_ylabel(ps.label("total torque demand M_2EM", "Nm"))
    ax.set_title(f"Optimal torque split (plant oracle), traction, V_DC = {v_dc:g} V, T = {t:g} °C (cf. fig. 3.1)")
    ps.legend_outside(ax, where="below", ncol=2)
    fig.tight_layout()
    return ps.save(fig, path, dpi=120)
