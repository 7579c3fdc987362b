#!/usr/bin/env python3
"""Chapter 4 on this plant: sensitivity, observer validation, SQP check, the four scenarios, DP, thermal-aware split.

    python scripts/thermal_study.py [--out docs/thermal] [--jobs 2] [--quick]

Writes to --out: report.md (every figure below with the thesis's beside it),
fig4_3_sensitivity.png, fig4_6_observer.png, fig4_7_efficiency_error.png,
fig4_8_sqp_vs_table.png and, per scenario and formulation, the
`opener optimize` folder (u_opt.csv and the fig. 4.9-4.12 style plot).

Formulations of problem 4.3: "thesis" keeps both clutches closed (§4.5.2);
"vehicle" lets u_f = 0 decouple the front motor, as our vehicle and the ECU do.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import dataclasses
import pickle

from dbc.common.cli import OneLineParser  # noqa: E402
from firmware_py.core import observer as fo
from firmware_py.core.calibration import load_calibration  # noqa: E402
from vehicle_sim.bench.offline import plotstyle as ps  # noqa: E402
from vehicle_sim.bench.offline.ecu_adapter import ecu_factory
from vehicle_sim.bench.offline.executors import LocalExecutor  # noqa: E402
from vehicle_sim.bench.studies import observer_validation as ov  # noqa: E402
from vehicle_sim.bench.studies import optimize as opt  # noqa: E402
from vehicle_sim.bench.studies import thermal_opt as to  # noqa: E402
from vehicle_sim.driving.cycles import get_cycle
from vehicle_sim.loop.runner import run_offline
from vehicle_sim.plant.model import PlantOptions
from vehicle_sim.plant.parameters import load_params  # noqa: E402
from vehicle_sim.plant.pmsm import PMSM  # noqa: E402


def plt():
    import matplotlib  # deferred: matplotlib (with pyplot ~1.6 s to import) only where a figure is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as p

    ps.apply(matplotlib)
    return p


# -- fig. 4.3 ---------------------------------------------------------------------------------
def sensitivity(out: Path) -> dict:
    mot = PMSM(load_params().pmsm)
    temps = np.linspace(30, 150, 25)
    rows = {}
    p = plt()
    fig, axes = p.subplots(1, 2, figsize=(11, 4))
    for rpm in (6000, 8000, 10000):
        w = rpm * math.pi / 30
        m = 30000.0 / w
        e_s = np.array([mot.efficiency(m, w, t, 60.0, 360.0) for t in temps]) * 100
        e_r = np.array([mot.efficiency(m, w, 60.0, t, 360.0) for t in temps]) * 100
        d1, d2 = e_s[0] - e_s[-1], e_r[0] - e_r[-1]
        rows[rpm] = {"torque_nm": m, "d_eta1_pp": d1, "d_eta2_pp": d2, "ratio": (d1 - d2) / d1}
        axes[0].plot(temps, e_s, label=f"{rpm} rpm, {m:.0f} Nm")
        axes[1].plot(temps, e_r, label=f"{rpm} rpm, {m:.0f} Nm")
    axes[0].set_title("η over T_stat (T_rot = 60 °C): Δη₁", fontsize=10)
    axes[1].set_title("η over T_rot (T_stat = 60 °C): Δη₂", fontsize=10)
    for a in axes:
        a.set_xlabel("temperature [°C]")
        a.set_ylabel("motor + inverter efficiency [%]")
        a.grid(alpha=0.3)
    ps.legend_outside(axes[1], title="at 30 kW")
    fig.suptitle("fig. 4.3: sensitivity of the PMSM's efficiency to its temperatures at 30 kW, high speed, 360 V", fontsize=10)
    fig.tight_layout()
    ps.save(fig, out / "fig4_3_sensitivity.png")
    return rows


# -- fig. 4.6 / 4.7 ---------------------------------------------------------------------------------
def _record(run):
    return ov.record(run)


def observer(out: Path, jobs: int, quick: bool) -> dict:
    runs = ov.RUNS[:2] if quick else ov.RUNS
    traces = sorted(LocalExecutor(jobs).map_unordered(_record, list(runs)), key=lambda t: runs.index(t.run))
    thesis_p = load_calibration().ecu.observer
    fitted, info = ov.fit(traces, thesis_p)   # on every run: the model has to serve cold starts and hot motorways
    res = {"thesis": [ov.evaluate(t, thesis_p, "thesis") for t in traces],
           "fitted": [ov.evaluate(t, fitted, "fitted") for t in traces]}
    p = plt()
    fig, axes = p.subplots(1, 2, figsize=(12, 4.2))
    for ax, tr, r, rf in zip(axes, traces[:2], res["thesis"][:2], res["fitted"][:2]):
        tt = tr.t / 60
        front, rear = ps.series_colour(0), ps.series_colour(3)
        ax.plot(tt, tr.t_stat_f, color=front, label="front stator, plant ('measured')")
        ax.plot(tt, r.est_f, color=front, ls="--", label="front, observer, thesis parameters")
        ax.plot(tt, rf.est_f, color=front, ls=":", label="front, observer, fitted parameters")
        ax.plot(tt, tr.t_stat_r, color=rear, label="rear stator, plant")
        ax.plot(tt, r.est_r, color=rear, ls="--", label="rear, observer, thesis parameters")
        ax.plot(tt, rf.est_r, color=rear, ls=":", label="rear, observer, fitted parameters")
        ax.set_title(f"{tr.run.name}: T_amb {tr.run.ambient_c:g} °C, T_cool(0) {tr.run.init[2]:g} °C", fontsize=10)
        ax.set_xlabel("time [min]")
        ax.set_ylabel("stator temperature [°C]")
        ax.grid(alpha=0.3)
    ps.legend_outside(axes[-1])
    fig.suptitle("fig. 4.6: the ECU's observer (eq. 4.6, open loop) against the plant's thermal model", fontsize=10)
    fig.tight_layout()
    ps.save(fig, out / "fig4_6_observer.png")
    fig, axes = p.subplots(1, 2, figsize=(12, 4))
    for ax, r in zip(axes, res["thesis"][:2]):
        ax.hist(r.eta_f, bins=60, alpha=0.6, color=ps.series_colour(0), label="front")
        ax.hist(r.eta_r, bins=60, alpha=0.6, color=ps.series_colour(3), label="rear")
        ax.axvline(ov.ETA_TARGET_PCT, color=ps.REFERENCE, ls="--", label="0.8 % (thesis's maximum)")
        ax.set_yscale("log")
        ax.set_xlabel("|η(observer) - η(plant)| [percentage points]")
        ax.set_title(f"{r.run.name}: max {r.eta_err_max_pct:.2f} pp", fontsize=10)
    ps.legend_outside(axes[-1])
    fig.suptitle("fig. 4.7: efficiency error from the observer's temperatures (rotor held at the run's mean)", fontsize=10)
    fig.tight_layout()
    ps.save(fig, out / "fig4_7_efficiency_error.png")
    rotor = [float(max(t.t_rot_f.max() - t.t_rot_f.min(), t.t_rot_r.max() - t.t_rot_r.min())) for t in traces]
    return {"results": res, "fitted": fitted, "fit_info": info, "thesis_params": thesis_p, "rotor_swing_k": rotor}


# -- §4.5.2 and §4.6 ---------------------------------------------------------------------------------
def _scenario(args):
    key, formulation, mm = args
    s = to.SCENARIOS[key]
    prob = to.build_problem(s.cycle, s.t_from, s.t_to, s.init, declutch=formulation == "vehicle")
    return key, formulation, opt.optimize(prob, mm, 0.5, dp=True, multistart=True, scenario=s)


def _closed_loop(args):
    """One whole cycle in the car: the ECU's design against the thermal plant, from the scenario's temperatures."""
    key, design = args
    s = to.SCENARIOS[key]
    opts = PlantOptions(sync=True, ambient_c=25.0, initial_temperatures_c=s.init)
    r = run_offline(get_cycle(s.cycle), ecu_factory(load_calibration(), design), load_params(), opts)
    return key, design, r.metrics


def closed_loop(keys, jobs: int) -> dict:
    tasks = [(k, d) for k in keys for d in ("BM1", "THERMAL", "BM13")]
    return {(k, d): m for k, d, m in LocalExecutor(jobs).map_unordered(_closed_loop, tasks)}


def main() -> int:
    ap = OneLineParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("docs/thermal"))
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="two observer runs, two scenarios (a smoke run)")
    ap.add_argument("--report-only", action="store_true", help="rewrite report.md from the last run's results.pickle")
    ap.add_argument("--redo-observer", action="store_true", help="rerun the observer validation only, rewrite the report")
    a = ap.parse_args()
    if a.report_only or a.redo_observer:
        d = list(pickle.loads((a.out / "results.pickle").read_bytes()))
        if a.redo_observer:
            d[1] = _strip(observer(a.out, a.jobs, a.quick))
            (a.out / "results.pickle").write_bytes(pickle.dumps(tuple(d)))
        for (key, form), res in d[3].items():   # the scenario folders, from the same results
            opt.write(res, a.out / f"scenario_{key}_{form}")
        report(a.out, *d)
        print(f"wrote {a.out / 'report.md'}")
        return 0
    a.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    mm = load_calibration().motor_map
    sens = sensitivity(a.out)
    print("fig. 4.3 sensitivity:", {k: {kk: round(vv, 3) for kk, vv in v.items()} for k, v in sens.items()})
    obsr = observer(a.out, a.jobs, a.quick)
    for lab in ("thesis", "fitted"):
        for r in obsr["results"][lab]:
            print(f"observer ({lab}) {r.run.name}: T error max {r.t_err_max_k:.1f} K (rms {r.t_err_rms_k:.1f}), "
                  f"η error max {r.eta_err_max_pct:.2f} pp (stator share {r.eta_err_stator_max_pct:.2f}, "
                  f"rotor at 60 °C {r.eta_err_rotor60_max_pct:.2f})")
    nedc = to.build_problem("nedc", 0, 200, (60,) * 5, hold=True, u_max=0.5, both_regen=False)
    nres = opt.optimize(nedc, mm, 0.25, dp=True)
    opt.write(nres, a.out / "nedc_0-200_held")
    (a.out / "nedc_0-200_held" / "fig4_8_sqp_vs_table.png").replace(a.out / "fig4_8_sqp_vs_table.png")
    print(opt.text(nres))
    keys = list(to.SCENARIOS)[:2] if a.quick else list(to.SCENARIOS)
    tasks = [(k, f, mm) for k in keys for f in ("thesis", "vehicle")]
    scen = {}
    for key, form, res in LocalExecutor(a.jobs).map_unordered(_scenario, tasks):
        scen[(key, form)] = res
        opt.write(res, a.out / f"scenario_{key}_{form}")
        print(f"[{form}]", opt.text(res).replace("\n", "\n   "))
    loop = closed_loop(keys, a.jobs)
    for (k, d), m in sorted(loop.items()):
        print(f"closed loop {k} {d}: ΔSOC {m['dsoc_pct']:.4f} %, {m['energy_kwh']:.4f} kWh, {m['switches']} switches")
    args = (sens, _strip(obsr), nres, scen, keys, time.perf_counter() - t0, loop)

    (a.out / "results.pickle").write_bytes(pickle.dumps(args))
    report(a.out, *args)
    print(f"wrote {a.out / 'report.md'} ({time.perf_counter() - t0:.0f} s)")
    return 0


def _strip(obsr: dict) -> dict:
    """The observer results without their per-sample arrays (the pickle stays small)."""
    keep = {k: v for k, v in obsr.items() if k != "results"}
    keep["results"] = {lab: [dataclasses.replace(r, est_f=None, est_r=None, eta_f=None, eta_r=None) for r in rs]
                       for lab, rs in obsr["results"].items()}
    return keep


def report(out, sens, obsr, nres, scen, keys, wall, loop=None) -> None:
    L = ["# Temperature optimisation of chapter 4 on this plant", "",
         f"`python scripts/thermal_study.py` ({wall:.0f} s on two cores).", "",
         "## Sensitivity (fig. 4.3, eq. 4.10/4.11)", "",
         "30 kW at high speed, 360 V; Δη₁: T_stat 30 → 150 °C at T_rot = 60 °C; Δη₂: T_rot 30 → 150 °C at T_stat = 60 °C.", "",
         "| speed | torque | Δη₁ [pp] | Δη₂ [pp] | (Δη₁-Δη₂)/Δη₁ |", "|---|---|---|---|---|"]
    for rpm, r in sens.items():
        L.append(f"| {rpm} rpm | {r['torque_nm']:.0f} Nm | {r['d_eta1_pp']:.2f} | {r['d_eta2_pp']:.2f} | {100 * r['ratio']:.0f} % |")
    d1 = [r["d_eta1_pp"] for r in sens.values()]
    d2 = [r["d_eta2_pp"] for r in sens.values()]
    rotor = ("a hotter rotor *raises* η at every one of these speeds (Δη₂ < 0)" if max(d2) < 0 else
             "a hotter rotor lowers η at every one of these speeds" if min(d2) > 0 else
             f"a hotter rotor lowers η at {', '.join(f'{k} rpm' for k, r in sens.items() if r['d_eta2_pp'] > 0)} "
             f"and raises it at {', '.join(f'{k} rpm' for k, r in sens.items() if r['d_eta2_pp'] <= 0)}")
    L += ["", "The thesis: the rotor about 20 % less sensitive than the stator, both lowering η, and deviations "
          "\"of more than 5 %\" over the range. Our PMSM model has smaller deviations: a hotter stator costs "
          f"{min(d1):.2f}-{max(d1):.2f} pp (the copper resistance rises 0.39 %/K, but at 30 kW and high speed "
          f"copper is not the dominant loss), and {rotor}. The magnet's flux falls with temperature (-0.1 %/K), "
          "which needs more q-current per Nm; in field weakening, though, the inverter's voltage limit and not the "
          "magnet sets the air-gap flux, so the iron loss does not change, and a weaker magnet needs less "
          "d-current to be weakened, which at high speed and 30 kW can outweigh the extra q-current "
          "(docs/plant.md). The thesis's black-box Simulink map does not say which losses it contains; ours "
          "follows from the physics it names.", "",
          "![fig 4.3](fig4_3_sensitivity.png)", "",
          "## Observer validation (§4.5.1, fig. 4.6/4.7)", "",
          "The ECU's observer (eq. 4.6, open loop, rotors held) on each run's torques and speeds against the "
          "plant's thermal model. η error: rotor held at the run's mean rotor temperature (the thesis picks "
          "such constants per run); 'stator share': the plant's rotor temperature on both sides, so only the "
          "stator model's error counts; 'rotor 60 °C': the ECU calibration's constant rotor instead. "
          f"Targets: ±{ov.TEMP_TARGET_K:g} K and {ov.ETA_TARGET_PCT:g} %.", "",
          "| run | parameters | T error max [K] | rms [K] | η error max [pp] | p99 | stator share | rotor 60 °C |",
          "|---|---|---|---|---|---|---|---|"]
    for lab in ("thesis", "fitted"):
        for r in obsr["results"][lab]:
            L.append(f"| {r.run.name} | {lab} | {r.t_err_max_k:.1f} | {r.t_err_rms_k:.1f} | {r.eta_err_max_pct:.2f} | "
                     f"{r.eta_err_p99_pct:.2f} | {r.eta_err_stator_max_pct:.2f} | {r.eta_err_rotor60_max_pct:.2f} |")
    tp, fp, info = obsr["thesis_params"], obsr["fitted"], obsr["fit_info"]
    L += ["", "| | α [1/s] | β [°C/(W s)] | γ [1/s] | δ [1/s] | eigenvalues [1/s] | Euler limit (eq. 4.15) |",
          "|---|---|---|---|---|---|---|"]

    for lab, q in (("thesis (§4.2.1)", tp), ("fitted to our plant", fp)):
        ev = fo.eigenvalues(q)
        L.append(f"| {lab} | {q.alpha_per_s:.4g} | {q.beta_c_per_ws:.4g} | {q.gamma_per_s:.4g} | {q.delta_per_s:.4g} | "
                 f"{', '.join(f'{x:.4f}' for x in ev)} | ΔT < {fo.max_stable_step(q):.0f} s |")
    def verdict(lab):
        rs = obsr["results"][lab]
        t_ok = sum(r.t_err_max_k <= ov.TEMP_TARGET_K for r in rs)
        e_ok = sum(r.eta_err_stator_max_pct <= ov.ETA_TARGET_PCT for r in rs)
        return f"{t_ok} of {len(rs)} runs within ±{ov.TEMP_TARGET_K:g} K, {e_ok} of {len(rs)} within {ov.ETA_TARGET_PCT:g} pp (stator share)"

    at_bound = [n for n, v in (("α", fp.alpha_per_s), ("γ", fp.gamma_per_s), ("δ", fp.delta_per_s))
                if v >= 0.999 * ov.MAX_RATE_PER_S]
    bound_note = (f"The rates were bounded at {ov.MAX_RATE_PER_S:g} 1/s and {', '.join(at_bound)} sit on the bound (unbounded, "
                  "our plant's coolant loop, with its radiator and thermostatic fan, fits best as an instantaneous average "
                  "of stators and ambient, and the Euler step at ΔT = 1 s lands on the limit of eq. 4.15); "
                  if at_bound else f"The rates were bounded at {ov.MAX_RATE_PER_S:g} 1/s; none of them reached the bound; ")
    L += ["", f"Fitted by `scipy.optimize.least_squares` on all runs' stator temperatures at ΔT = 1 s (rms {info['rms_k']:.2f} K, "
          f"{info['nfev']} evaluations). Thesis values: {verdict('thesis')}; fitted: {verdict('fitted')}. "
          + bound_note
          + f"the fitted coupling of stator heating to |ω M| (β) is {'lower' if fp.beta_c_per_ws < tp.beta_c_per_ws else 'higher'} "
          "than the thesis's. The η error "
          f"that remains comes from holding the rotor constant: in these runs our rotors move by "
          f"{min(obsr['rotor_swing_k']):.0f}-{max(obsr['rotor_swing_k']):.0f} K, and "
          "our PMSM's efficiency is sensitive to the rotor (fig. 4.3). The shipped ECU calibration keeps the "
          "thesis's values (its estimates feed derating and the THERMAL design); the fitted ones are above, to "
          "put into `[observer]` of ecu.toml for this plant.", "",
          "![fig 4.6](fig4_6_observer.png)", "", "![fig 4.7](fig4_7_efficiency_error.png)", "",
          "## SQP against the chapter-3 optimum (§4.5.2, fig. 4.8)", ""]
    d = nres.summary()
    L += [f"NEDC 0-200 s, temperatures held at 60 °C, u_f ≤ 0.5, rear-only recuperation, u_f,0 = 0.25: "
          f"SQP {d['j_kwh']:.5f} kWh, chapter-3 table {d['lut_kwh']:.5f} kWh: SQP "
          f"{100 * (d['j_kwh'] / d['lut_kwh'] - 1):+.2f} % against the table (target: within 0.5 %; thesis "
          "0.11455 against 0.11416 kWh, +0.3 %). Both clutches stay closed in this problem (§4.5.2), so the "
          "table's one-motor steps still pay the front's drag, and SQP's answer, 0.5 wherever torque flows, is "
          "a little better than the table's.", "", "![fig 4.8](fig4_8_sqp_vs_table.png)", "",
          "## The four scenarios (§4.6, fig. 4.9-4.12) and the global optimum", "",
          "ΔT = 1 s, u_f,0 = 0.5, T_amb = 25 °C, both motors recuperate. *thesis*: both clutches closed, the "
          "thesis's problem. *vehicle*: u_f = 0 decouples the front motor (no front losses), as our vehicle "
          "and the ECU do; the objective then jumps at u_f = 0, which SQP cannot see.", "",
          "| scenario | formulation | J* SQP [kWh] | thesis J* | DP [kWh] | SQP's gap to DP | multi-start SQP | "
          "temperature-blind table | thermal-aware table | 50:50 |", "|---|---|---|---|---|---|---|---|---|---|"]
    for k in keys:
        for form in ("thesis", "vehicle"):
            r = scen.get((k, form))
            if r is None:
                continue
            s = r.summary()
            L.append(f"| {k} {s['from_s']:g}-{s['to_s']:g} s {tuple(int(x) for x in s['init_c'])} | {form} | "
                     f"{s['j_kwh']:.4f} | {s['thesis_j_kwh']:.3f} | {s['dp_kwh']:.4f} | {s['sqp_gap_to_dp_pct']:+.2f} % | "
                     f"{s['multistart_kwh']:.4f} | {s.get('blind_kwh', s['lut_kwh']):.4f} | {s['thermal_kwh']:.4f} | "
                     f"{s['fifty_kwh']:.4f} |")
    L += ["", "DP grid: u_f in steps of 0.02, (T_f,stat, T_r,stat, T_cool) on 9 x 9 x 5 points over the range the "
          "extreme policies reach (+1 K), value function linear between them; the DP's policy is re-simulated "
          "exactly and then polished by SLSQP. Its error is reported per run in each scenario's u_opt folder "
          "(`opener optimize --json`: `dp_grid.interpolation_gap_wh`, the DP's own estimate against the "
          "re-simulated energy, and `quantisation_bound_wh`, a bound on what the u_f grid can cost):", ""]
    for k in keys:
        for form in ("thesis", "vehicle"):
            r = scen.get((k, form))
            if r is not None and r.dp is not None:
                g = r.dp.extra
                L.append(f"- {k} ({form}): interpolation gap {g['interpolation_gap_wh']:.4f} Wh, "
                         f"u_f quantisation bound {g['quantisation_bound_wh']:.4f} Wh, {r.dp.method}, {r.dp.wall_s:.1f} s")
    veh = [scen[(k, "vehicle")].summary() for k in keys if (k, "vehicle") in scen]
    gaps = [v["sqp_gap_to_dp_pct"] for v in veh]
    table_gap = [100 * (v.get("blind_kwh", v["lut_kwh"]) / v["dp_kwh"] - 1) for v in veh]
    ftp = scen.get(("ftp75", "thesis"))
    L += ["", "What this says:", ""]
    if ftp is not None:
        f = ftp.summary()
        L.append(f"- FTP-75 is the one cycle we share with the thesis: J* {f['j_kwh']:.3f} kWh against its "
                 f"{f['thesis_j_kwh']:.3f} kWh ({100 * (f['j_kwh'] / f['thesis_j_kwh'] - 1):+.1f} %). The other three "
                 "are the Artemis stand-ins for AVL's cycles, so their J* compare in kind only.")
    L += ["- In the thesis's formulation the problem is benign on our plant: every SQP start, the DP and 50:50 "
          "land within a few Wh, and the optimum shares torque almost equally with a slight shift towards the "
          "cooler motor (the temperatures do approach each other, as in fig. 4.9-4.11). The thesis's 0.5-5 % gains "
          "from thermal awareness need a PMSM whose efficiency moves by > 5 % over its temperature range; ours "
          f"moves by at most {max(max(abs(r['d_eta1_pp']), abs(r['d_eta2_pp'])) for r in sens.values()):.1f} pp "
          "(fig. 4.3 above)."]
    if gaps:
        L.append(f"- With the clutch in the problem SQP is stuck: the cheapest decision, declutching the front, sits "
                 f"behind a jump its gradient cannot see, from every start; the DP finds it and lies "
                 f"{min(gaps):.1f}-{max(gaps):.1f} % below SQP. This is the thesis's own warning (fig. 4.12: SQP finds "
                 f"local minima), sharpened. The chapter-3 table, which knows the clutch, is within "
                 f"{min(table_gap):.2f}-{max(table_gap):.2f} % of the DP optimum there.")
    L += ["- The thermal-aware table (the ECU's THERMAL design: the chapter-3 table read at the observer's "
          "temperatures) is within a fraction of a per cent of the temperature-blind one on these segments, and "
          "in the car (below): the table's temperature axes (20/60/100/140 °C, nearest point) and our plant's "
          "small sensitivity leave little to gain. It runs online (`--strategy THERMAL`, also over CAN).", ""]
    if loop:
        L += ["## The thermal-aware split in the car", "",
              "Whole cycles, closed loop: the ECU (THERMAL: the table read at the observer's stator temperatures; "
              "BM1: the same table at 60 °C; BM13 for scale) against the plant with its thermal model running, "
              "clutch synchronisation on, from each scenario's initial temperatures at 25 °C ambient.", "",
              "| cycle | BM1 ΔSOC [%] | THERMAL ΔSOC [%] | THERMAL vs BM1 | BM13 ΔSOC [%] | switches BM1 / THERMAL |",
              "|---|---|---|---|---|---|"]
        for k in keys:
            b, t, h = loop.get((k, "BM1")), loop.get((k, "THERMAL")), loop.get((k, "BM13"))
            if b and t and h:
                L.append(f"| {k} | {b['dsoc_pct']:.4f} | {t['dsoc_pct']:.4f} | {100 * (t['dsoc_pct'] / b['dsoc_pct'] - 1):+.2f} % | "
                         f"{h['dsoc_pct']:.4f} | {b['switches']} / {t['switches']} |")
        L.append("")
    (out / "report.md").write_text("\n".join(L) + "\n", encoding="utf-8")
    (out / "summary.json").write_text(json.dumps(
        {f"{k}/{f}": r.summary() for (k, f), r in scen.items()} | {"nedc_0-200_held": nres.summary()},
        indent=1, default=float) + "\n", encoding="utf-8")


if __name__ == "__main__":
    raise SystemExit(main())
