#!/usr/bin/env python3
"""Generate the ECU's motor map from a plant parameter file (thesis §3.1).

    python scripts/generate_calibration.py [--params FILE] [--out firmware_py/cal/motor_map.npz]
                                           [--uf-max 0.5] [--plot docs/figures/fig3_1_uf_table.png]

This is the one place that uses both the plant model and the firmware: it
evaluates the plant's PMSM loss model (the thesis's "EM model in
Matlab/Simulink") for every split u_f in {0, 0.05, ..., u_f,max} at every grid
point (M_2EM, n, V_DC, T_stat,f, T_stat,r), keeps the u_f of least electrical
power (eq. 3.4; u_f = 0 leaves the front decoupled and costs nothing), for
traction and recuperation, and derives the threshold line M_threshold(n) of the
suboptimal design from it (at 305 V and 60 °C, the thesis's fig. 3.1), refined
by bisection between grid points. The rotor temperatures are held at 60 °C, as
the thesis's thermal model holds them.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from dbc.common.cli import OneLineParser

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dbc.common.units import RPM  # noqa: E402
from firmware_py.core.limits import envelope_torque
from firmware_py.core.motor_map import DEFAULT_MAP, load_motor_map, save_motor_map  # noqa: E402
from firmware_py.core.split import hysteresis_bounds, threshold_torque
from vehicle_sim.plant.parameters import DEFAULT_PARAMS, load_params  # noqa: E402
from vehicle_sim.plant.pmsm import PMSM  # noqa: E402

ROTOR_C = 60.0
TRACTION_TORQUE = np.arange(0.0, 420.0 + 1e-9, 5.0)
RECUP_TORQUE = -TRACTION_TORQUE[::-1]
SPEED_RPM = np.arange(0.0, 10000.0 + 1e-9, 250.0)
VOLTAGE = np.array([260.0, 285.0, 305.0, 325.0, 345.0])
TEMPS = np.array([20.0, 60.0, 100.0, 140.0])


def power(motor: PMSM, m_total: float, u: float, w: float, v: float, tf: float, tr: float) -> float | None:
    mf = u * m_total
    mr = m_total - mf
    lim = motor.max_torque(w, v, ROTOR_C)
    if abs(mf) > lim + 1e-9 or abs(mr) > lim + 1e-9:
        return None
    p = mr * w + motor.loss(mr, w, tr, ROTOR_C, v)
    if u > 0.0:
        p += mf * w + motor.loss(mf, w, tf, ROTOR_C, v)
    return p


def best(motor: PMSM, m_total: float, w: float, v: float, tf: float, tr: float, grid) -> float:
    if m_total == 0.0:
        return 0.0
    best_u, best_p = None, 0.0
    for u in grid:
        p = power(motor, m_total, u, w, v, tf, tr)
        if p is not None and (best_u is None or p < best_p - 1e-9):
            best_u, best_p = u, p
    return grid[-1] if best_u is None else best_u


def _slab(args):
    """One speed column of a table: u_f over (M, V, T_f, T_r)."""
    params_path, torques, rpm, grid = args
    motor = PMSM(load_params(params_path).pmsm)
    w = rpm * RPM
    out = np.zeros((len(torques), len(VOLTAGE), len(TEMPS), len(TEMPS)))
    for i, m in enumerate(torques):
        for k, v in enumerate(VOLTAGE):
            for a, tf in enumerate(TEMPS):
                for b, tr in enumerate(TEMPS):
                    out[i, k, a, b] = best(motor, float(m), w, float(v), float(tf), float(tr), grid)
    return out


def table(params_path: str, torques: np.ndarray, grid, jobs: int) -> np.ndarray:
    work = [(params_path, torques.tolist(), float(n), grid) for n in SPEED_RPM]
    with ProcessPoolExecutor(jobs) as ex:
        cols = list(ex.map(_slab, work))
    return np.stack(cols, axis=1)  # (M, n, V, Tf, Tr)


def threshold_line(motor: PMSM, v: float = 305.0, t: float = 60.0) -> np.ndarray:
    """Lowest total torque at which two motors (u_f = 0.5) beat one, per speed, by bisection."""
    out = []
    for rpm in SPEED_RPM:
        w = rpm * RPM
        m_max1 = motor.max_torque(w, v, t)
        if m_max1 <= 0.0:
            out.append(0.0)
            continue

        def gain(m: float) -> float:  # > 0: two motors cheaper
            p1 = power(motor, m, 0.0, w, v, t, t)
            p2 = power(motor, m, 0.5, w, v, t, t)
            return (p1 if p1 is not None else np.inf) - p2

        hi = m_max1  # beyond one motor's envelope two are needed anyway
        if gain(hi) <= 0.0:
            out.append(hi)
            continue
        lo = 1e-3
        if gain(lo) > 0.0:
            out.append(0.0)
            continue
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if gain(mid) > 0.0:
                hi = mid
            else:
                lo = mid
        out.append(hi)
    return np.array(out)


def plot(mm, path: Path) -> None:
    import matplotlib  # deferred: matplotlib (with pyplot ~1.6 s to import) only where a figure is drawn
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vehicle_sim.bench.offline import plotstyle as ps

    t = mm.traction
    k = int(np.argmin(np.abs(t.voltage_v - 305.0)))
    j = int(np.argmin(np.abs(t.t_front_c - 60.0)))
    u = t.u_f[:, :, k, j, j].copy()
    env2 = np.array([2 * envelope_torque(mm.envelope, n, 305.0) for n in t.speed_rpm])
    u[t.torque_nm[:, None] > env2[None, :] + 1e-6] = np.nan
    fig, ax = plt.subplots(figsize=(8, 6))
    pc = ax.pcolormesh(t.speed_rpm, t.torque_nm, u, shading="nearest", cmap="viridis", vmin=0, vmax=0.5)
    n = np.linspace(0, mm.envelope.max_speed_rpm, 400)
    thr = np.array([threshold_torque(mm, x) for x in n])
    ax.plot(n, thr, "-", color=ps.series_colour(3), lw=2, label="threshold line M_threshold(n) (BM2)")
    f, g = zip(*(hysteresis_bounds(threshold_torque(mm, x), x, 40.0, 10.0, mm.envelope.max_speed_rpm) for x in n))
    ax.plot(n, f, "--", color=ps.strategy_colour("BM13"), lw=1.2, label="BM13 hysteresis (α = 40, β = 10 Nm)")
    ax.plot(n, g, "--", color=ps.strategy_colour("BM13"), lw=1.2)
    ax.plot(t.speed_rpm, env2, "-", color=ps.REFERENCE, lw=1, label="2-motor envelope")
    ax.set_ylim(0, 430)
    fig.colorbar(pc, ax=ax, label="u_f,opt")
    ax.set_xlabel(ps.label("motor speed n", "rpm"))
    ax.set_ylabel(ps.label("total torque demand M_2EM", "Nm"))
    ax.set_title("ECU table u_f,opt, traction, V_DC = 305 V, T_rot = T_stat = 60 °C (cf. thesis fig. 3.1)", fontsize=9)
    ps.legend_outside(ax, where="below", ncol=3)
    fig.tight_layout()
    ps.save(fig, path, dpi=120)


def main() -> int:
    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--params", type=Path, default=DEFAULT_PARAMS)
    ap.add_argument("--out", type=Path, default=DEFAULT_MAP)
    ap.add_argument("--uf-max", type=float, default=0.5, help="largest u_f considered (thesis §3.1: 0.5)")
    ap.add_argument("--plot", type=Path, default=ROOT / "docs" / "figures" / "fig3_1_uf_table.png")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    a = ap.parse_args()
    params = load_params(a.params)
    steps = int(round(a.uf_max / 0.05))
    grid = tuple(round(0.05 * i, 2) for i in range(steps + 1))
    t0 = time.perf_counter()
    trac = table(str(a.params), TRACTION_TORQUE, grid, a.jobs)
    rec = table(str(a.params), RECUP_TORQUE, grid, a.jobs)
    motor = PMSM(params.pmsm)
    thr = threshold_line(motor)
    p = params.pmsm
    try:
        rel = str(Path(a.params).resolve().relative_to(ROOT))
    except ValueError:
        rel = str(a.params)
    meta = {
        "plant": params.meta.name,
        "plant_version": params.meta.version,
        "plant_params_file": rel,
        "plant_params_sha256": params.digest,
        "uf_grid": list(grid),
        "rotor_temperature_c": ROTOR_C,
        "threshold_at": {"voltage_v": 305.0, "stator_c": 60.0, "rotor_c": ROTOR_C},
        "envelope": {"peak_torque_nm": p.peak_torque_nm, "rated_power_w": p.rated_power_w,
                     "max_speed_rpm": p.max_speed_rpm, "taper_start_rpm": p.taper_start_rpm,
                     "nominal_dc_voltage_v": p.nominal_dc_voltage_v},
        "units": {"torque": "Nm (total of both motors, M_2EM)", "speed": "rpm (EM)", "voltage": "V (DC link)",
                  "temperature": "°C (stator)", "u_f": "front share of M_2EM (eq. 3.1)"},
        "axes_order": ["torque_nm", "speed_rpm", "voltage_v", "t_front_c", "t_rear_c"],
        "generator": "scripts/generate_calibration.py",
    }
    arrays = {}
    for prefix, tq, tab in (("traction", TRACTION_TORQUE, trac), ("recuperation", RECUP_TORQUE, rec)):
        arrays.update({f"{prefix}_torque_nm": tq, f"{prefix}_speed_rpm": SPEED_RPM, f"{prefix}_voltage_v": VOLTAGE,
                       f"{prefix}_t_front_c": TEMPS, f"{prefix}_t_rear_c": TEMPS, f"{prefix}_u_f": tab})
    arrays["threshold_speed_rpm"] = SPEED_RPM
    arrays["threshold_torque_nm"] = thr
    a.out.parent.mkdir(parents=True, exist_ok=True)
    save_motor_map(a.out, arrays, meta)
    mm = load_motor_map(a.out)  # what the ECU will read, validated
    print(f"wrote {a.out} ({a.out.stat().st_size / 1024:.0f} KiB) from {rel} "
          f"({params.meta.name} {params.meta.version}, sha256 {params.digest}) in {time.perf_counter() - t0:.0f} s")
    print(f"  traction table {trac.shape}, recuperation table {rec.shape}, u_f grid {grid[0]}..{grid[-1]}")
    print("  threshold line (n rpm: M Nm): " + ", ".join(f"{n:.0f}: {m:.1f}" for n, m in zip(SPEED_RPM[::4], thr[::4])))
    if a.plot:
        a.plot.parent.mkdir(parents=True, exist_ok=True)
        plot(mm, a.plot)
        print(f"wrote {a.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
