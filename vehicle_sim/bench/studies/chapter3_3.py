"""The study's outputs for thesis §3.3.3: synchronisation effects and the switch predictor.

Written by ``opener study`` when the study has the clutch synchronisation on
or a predictive design (``--preset chapter3.3``):

* ``prediction_tables.md`` - table 3.6 per cycle (suboptimal, predictive at
  N = 2/4/6 s, perfect prediction), tables 3.7 (ΔSOC_imp) and 3.8 (#switches)
  for the suboptimal, predictive (N = 4 s) and hysteresis (BM13) designs,
  each with the thesis's figures beside ours;
* ``fig3_19_prediction_interval.png`` - ΔSOC_imp over the prediction interval N;
* ``fig3_18_sync_closeup.png`` - one unnecessary switch of the suboptimal
  design close up (front and rear motor speed, clutch state, u_f, front
  torque), and the same seconds with the perfect prediction.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

import numpy as np

from dbc.common.units import RAD_S_TO_RPM, TICK_S
from firmware_py.core.calfile import CalibrationError
from firmware_py.core.calibration import load_calibration
from firmware_py.core.predictor import load_predictors
from vehicle_sim.bench.offline import plotstyle as ps
from vehicle_sim.bench.offline.ecu_adapter import ecu_factory
from vehicle_sim.bench.studies.designs import PERFECT_RE, Job, appendix_b_table, perfect_predictor, setup_text, with_design
from vehicle_sim.driving.cycles import get_cycle
from vehicle_sim.driving.driver import DriverParams
from vehicle_sim.loop.report import plural
from vehicle_sim.loop.runner import run_offline
from vehicle_sim.plant.parameters import load_params

THESIS_CSV = Path(__file__).resolve().parents[2] / "data" / "thesis" / "appendix_b_predictive.csv"
HORIZONS = (2, 4, 6)


def _is_predictive(d: str) -> bool:
    return d.startswith("PRED") or PERFECT_RE.fullmatch(d) is not None


def applies(study) -> bool:
    return study.config.options.sync or any(_is_predictive(d) for _, d in study.results)


def load_thesis(path: Path = THESIS_CSV) -> dict[tuple[str, str], dict[str, Any]]:
    def num(x, f=float):
        return f(x) if x not in ("", None) else None

    with open(path, newline="", encoding="utf-8") as fh:
        return {(r["cycle"], r["design"]): {"dsoc_pct": num(r["dsoc_pct"]), "dsoc_imp_pct": num(r["dsoc_imp_pct"]),
                                            "switches": num(r["switches"], int),
                                            "switches_per_s": num(r["switches_per_s"]),
                                            "min_dt_s": num(r["min_dt_s"])}
                for r in csv.DictReader(fh)}


def _f(x, spec):
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def _cell(ours, theirs, spec):
    return f"{_f(ours, spec)} ({_f(theirs, spec)})"


def tables_text(study) -> str:
    r, cyc = study.results, study.config.cycles
    th = load_thesis() if study.config.duration_s is None else {}
    lines = [f"# Synchronisation effects and the switch predictor (§3.3.3; {setup_text(study.config)})", "",
             "Ours first, the thesis's in brackets (its AVL Urban/Extraurban/Highway cycles; here the Artemis "
             "stand-ins). PRED<N>: the predictive design, network trained without the cycle it is tested on "
             "where the predictor file has one; PERFECT<N>: every prediction correct (the oracle).", ""]
    rows = (("Suboptimal design (BM2)", "BM2"), ("Predictive design (PRED4)", "PRED4"), ("Hysteresis design (BM13)", "BM13"))
    for title, key, spec in (("Table 3.7: energy improvement ΔSOC_imp [% cmp. BM5]", "dsoc_imp_pct", ".2f"),
                             ("Table 3.8: number of driving-mode switches", "switches", "d")):
        present = [(label, d) for label, d in rows if all((c, d) in r for c in cyc)]
        if not present:
            continue
        lines += [f"## {title}", "", "| | " + " | ".join(cyc) + " |", "|---|" + "---|" * len(cyc)]
        for label, d in present:
            lines.append(f"| {label} | " + " | ".join(
                _cell(r[(c, d)].get(key), th.get((c, d), {}).get(key), spec) for c in cyc) + " |")
        lines.append("")
    order = ["BM2", "BM5", "PRED2", "PRED4", "PRED6", "PERFECT2", "PERFECT4", "PERFECT6", "BM13"]
    for c in cyc:
        cols = [d for d in order if (c, d) in r]
        if not any(_is_predictive(d) for d in cols):
            continue
        lines += [f"## Table 3.6 / appendix B (prediction results): {c}", "", appendix_b_table(r, c, cols), ""]
        tcols = [d for d in cols if (c, d) in th and th[(c, d)].get("dsoc_pct") is not None]
        if tcols:
            lines += ["Thesis:", "", appendix_b_table(th, c, tcols), ""]
    return "\n".join(lines)


def report_lines(study) -> list[str]:
    """The report's §3.3.3 section: what synchronisation costs, what prediction buys."""
    r, cyc = study.results, study.config.cycles
    out: list[str] = []
    if not applies(study):
        return out
    out += ["## Synchronisation effects and the switch predictor (§3.3.3)", ""]
    have = lambda d: all((c, d) in r for c in cyc)  # noqa: E731
    if have("BM2") and study.config.options.sync:
        sync_kwh = [r[(c, "BM2")].get("sync_kwh") or 0.0 for c in cyc]
        out.append("With the synchronisation on, every change to two motors first spins the front motor up to "
                   "axle speed (~0.5 s) before its clutch can close; BM2 pays "
                   + ", ".join(f"{c} {1000 * e:.0f} Wh ({plural(r[(c, 'BM2')].get('syncs', 0), 'sync')})"
                               for c, e in zip(cyc, sync_kwh)) + " for it.")
    for d, label in (("PRED4", "the predictive design (N = 4 s)"), ("PERFECT4", "the perfect prediction (N = 4 s)"),
                     ("BM13", "BM13")):
        if have(d) and have("BM2"):
            gain = [r[(c, d)]["dsoc_imp_pct"] - r[(c, "BM2")]["dsoc_imp_pct"] for c in cyc]
            drop = [100 * (1 - r[(c, d)]["switches"] / r[(c, "BM2")]["switches"]) if r[(c, "BM2")]["switches"] else 0
                    for c in cyc]
            out.append(f"- {label}: ΔSOC_imp {', '.join(f'{g:+.2f}' for g in gain)} pp against BM2 "
                       f"({', '.join(cyc)}), {min(drop):.0f}-{max(drop):.0f} % fewer switches.")
    if have("PERFECT4") and have("BM2"):
        better = sum(r[(c, "PERFECT4")]["dsoc_imp_pct"] > r[(c, "BM2")]["dsoc_imp_pct"] for c in cyc)
        out.append(f"The thesis's point, that following every optimal switch costs energy once synchronisation is "
                   f"modelled, holds here on {better} of {len(cyc)} cycles: the perfect prediction beats BM2 there "
                   "(thesis: on all four, by 0.1-0.4 pp).")
    if have("PRED4") and have("BM2"):
        rates = _held_out_rates(study, 4.0)
        above = [c for c in cyc if r[(c, "PRED4")]["dsoc_imp_pct"] > r[(c, "BM2")]["dsoc_imp_pct"]]
        out.append(f"The trained predictor (N = 4 s) beats BM2 on {len(above)} of {len(cyc)} cycles"
                   + (f" ({', '.join(above)})" if above else "")
                   + ("; its leave-one-cycle-out classification rates are "
                      + ", ".join(f"{c} {100 * v:.0f} %" for c, v in rates.items()) if rates else "")
                   + ". A wrong prediction keeps the car in the wrong mode for N seconds, so it costs more "
                   "than a correct one saves: the thesis saw the same where its rates were low (table 3.6, "
                   "Highway at N = 2 and 6 s), and reached BM2's energy at 69-78 %.")
    out.append("")
    return out


def _held_out_rates(study, horizon_s: float) -> dict[str, float]:
    """Balanced leave-one-cycle-out rates of the predictor file's networks (its metadata)."""
    try:
        meta = load_predictors(study.config.predictor_path).meta
    except CalibrationError:
        return {}
    loco = meta.get("leave_one_cycle_out", {})
    return {c: loco[f"{horizon_s:g}/{c}"]["rate_balanced"] for c in study.config.cycles
            if f"{horizon_s:g}/{c}" in loco}


# -- figures -----------------------------------------------------------------------------------
def interval_figure(study, path: Path) -> Path | None:
    """Fig. 3.19: ΔSOC_imp over the prediction interval N, per cycle."""
    import matplotlib  # deferred: matplotlib (with pyplot ~1.6 s to import) only where a figure is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    r, cyc = study.results, study.config.cycles
    if not any((c, f"PRED{h}") in r or (c, f"PERFECT{h}") in r for c in cyc for h in HORIZONS):
        return None
    ps.apply(matplotlib)
    fig, axes = plt.subplots(1, len(cyc), figsize=(3.4 * len(cyc), 3.8), squeeze=False, sharey=True)
    for ax, c in zip(axes[0], cyc):
        for stem, style, label, colour in (("PRED", "o-", "predictive (PREDN)", ps.strategy_colour("PRED4")),
                                           ("PERFECT", "s--", "perfect prediction (PERFECTN)", ps.REFERENCE)):
            pts = [(h, r[(c, f"{stem}{h}")]["dsoc_imp_pct"]) for h in HORIZONS if (c, f"{stem}{h}") in r]
            if pts:
                ax.plot([p[0] for p in pts], [p[1] for p in pts], style, color=colour, label=label)
        for d in ("BM2", "BM13"):
            if (c, d) in r:
                ax.axhline(r[(c, d)]["dsoc_imp_pct"], color=ps.strategy_colour(d), ls=":", lw=1.5, label=d)
        ax.set_title(c, fontsize=10)
        ax.set_xlabel("prediction interval N [s]")
        ax.set_xticks(HORIZONS)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("ΔSOC_imp [% cmp. BM5]")
    ps.legend_outside(axes[0][-1])
    fig.suptitle("fig. 3.19: energy improvement over the prediction interval (clutch synchronisation "
                 + ("on)" if study.config.options.sync else "off)"), fontsize=10)
    fig.tight_layout()
    return ps.save(fig, path)


def find_unnecessary_switch(s: dict, dt: float = TICK_S, max_gap_s: float = 1.0, quiet_s: float = 1.5) -> int | None:
    """Index of a change to two motors, after ``quiet_s`` in one-motor mode, undone within
    ``max_gap_s`` while the front clutch was still synchronising: a synchronisation for nothing.
    Of those, the one whose gap is closest to the ~0.5 s a synchronisation takes."""
    two = s["u_f"] > 0.0
    ups = np.flatnonzero(two[1:] & ~two[:-1]) + 1
    downs = np.flatnonzero(~two[1:] & two[:-1]) + 1
    quiet = int(round(quiet_s / dt))
    best, best_gap = None, math.inf
    for u in ups:
        k = np.searchsorted(downs, u)
        if k >= len(downs):
            break
        gap = (downs[k] - u) * dt
        if u < quiet or two[u - quiet:u].any() or gap > max_gap_s or s["v"][u] < 5.0:
            continue
        if np.any(s["clutch"][u:downs[k] + 1] == 1) and abs(gap - 0.5) < abs(best_gap - 0.5):
            best, best_gap = int(u), gap
    return best


CLUTCH_NAMES = ("open", "synchronising", "engaging", "closed", "disengaging")


def closeup_figure(study, path: Path) -> Path | None:
    """Fig. 3.18: one unnecessary switch of BM2 close up, and the same seconds with the perfect prediction."""
    import matplotlib  # deferred: matplotlib (with pyplot ~1.6 s to import) only where a figure is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt



    cfg = study.config
    if not cfg.options.sync:
        return None
    cname = "ftp75" if "ftp75" in cfg.cycles else cfg.cycles[0]
    cycle = get_cycle(cname)
    if cfg.duration_s is not None:
        cycle = cycle.truncated(cfg.duration_s)
    params = load_params(cfg.params_path)
    cal = load_calibration(cfg.ecu_path, cfg.map_path)
    drv = DriverParams(noise_seed=cfg.seed)
    sub = run_offline(cycle, ecu_factory(cal, "BM2"), params, cfg.options, driver=drv).series
    u = find_unnecessary_switch(sub)
    if u is None:
        return None
    job = Job(cname, "PERFECT4", cfg.options, cfg.params_path, cfg.ecu_path, cfg.map_path, cfg.duration_s, cfg.seed)
    pred = run_offline(cycle, ecu_factory(with_design(cal, "PERFECT4"), "PERFECT4", perfect_predictor(job, 4.0)),
                       params, cfg.options, driver=drv).series
    lo, hi = max(0, u - 100), min(len(sub["t"]), u + 300)
    ps.apply(matplotlib)
    rear_c, front_c, power_c, uf_c, clutch_c = (ps.series_colour(i) for i in (2, 0, 3, 1, 4))
    fig, axes = plt.subplots(4, 1, figsize=(9, 9), sharex=True, gridspec_kw={"height_ratios": [3, 2, 3, 2]})
    rpm = RAD_S_TO_RPM
    energy = {}
    for (ax, ax_s), s, title in (((axes[0], axes[1]), sub, "suboptimal design (BM2)"),
                                 ((axes[2], axes[3]), pred, "perfect prediction (PERFECT4)")):
        t = s["t"][lo:hi]
        ax.plot(t, s["w_r"][lo:hi] * rpm, color=rear_c, label="rear motor (axle) speed")
        ax.plot(t, s["w_f"][lo:hi] * rpm, color=front_c, label="front motor speed")
        ax.set_ylabel("speed [rpm]")
        ax3 = ax.twinx()
        # The front inverter's electrical power: it shows the spin-up (synchronisation) as well as the drive.
        ax3.plot(t, s["p_el_f"][lo:hi] / 1000.0, color=power_c, lw=0.9, label="front motor electrical power")
        ax3.set_ylabel("front power [kW]", color=power_c)
        e = float(np.sum(s["v_dc"][lo:hi] * s["i_batt"][lo:hi]) * TICK_S / 1000.0)
        energy[title] = e
        ax.set_title(f"{title}: battery energy over these {len(t) * TICK_S:.0f} s: {e:.1f} kJ", fontsize=10)
        h1, l1 = ax.get_legend_handles_labels()
        h3, l3 = ax3.get_legend_handles_labels()
        ps.legend_outside(ax, h1 + h3, l1 + l3, offset=0.1)  # past the power axis
        ax.grid(alpha=0.3)
        ax_s.step(t, s["u_f"][lo:hi], where="post", color=uf_c, label="u_f")
        ax_s.set_ylim(-0.1, 1.0)
        ax_s.set_ylabel("u_f", color=uf_c)
        ax4 = ax_s.twinx()
        ax4.step(t, s["clutch"][lo:hi], where="post", color=clutch_c, ls="--", label="front clutch")
        ax4.set_yticks(range(len(CLUTCH_NAMES)), CLUTCH_NAMES, fontsize=7)
        ax4.set_ylim(-0.3, len(CLUTCH_NAMES) - 0.7)
        ax_s.grid(alpha=0.3)
        h1, l1 = ax_s.get_legend_handles_labels()
        h4, l4 = ax4.get_legend_handles_labels()
        ps.legend_outside(ax_s, h1 + h4, l1 + l4, offset=0.14)  # past the clutch states
    axes[-1].set_xlabel(f"time in {cname} [s]")
    e_sub, e_pred = energy.values()
    fig.suptitle(f"fig. 3.18: an unnecessary switch and its synchronisation; predicted, the window costs "
                 f"{100 * (e_sub - e_pred) / e_sub:.1f} % less battery energy", fontsize=10)
    fig.tight_layout()
    return ps.save(fig, path)


def write(study, out: Path) -> list[Path]:
    path = out / "prediction_tables.md"
    path.write_text(tables_text(study) + "\n", encoding="utf-8")
    files = [path]
    if study.config.figures:
        for p in (interval_figure(study, out / "fig3_19_prediction_interval.png"),
                  closeup_figure(study, out / "fig3_18_sync_closeup.png")):
            if p is not None:
                files.append(p)
    return files
