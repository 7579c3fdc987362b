"""The calibration study of chapter 3: every design on every cycle, tabulated and plotted as the thesis does.

`opener study` runs each chosen design (the ECU's real code, in-process, at
the 10 ms step) on each chosen cycle, in parallel over the machine's cores,
and writes to its output folder:

* ``results.csv`` - one row per run, our figures and the thesis's beside them;
* ``tables.md`` / ``appendix_b_<cycle>.csv`` - tables in the shape of appendix B
  (basic designs BM1-BM5, time hysteresis BM6-BM12, threshold hysteresis
  BM13-BM20) and of tables 3.1-3.4;
* ``fig3_7_time_dsoc_imp.png``, ``fig3_8_time_switches.png``,
  ``fig3_9_threshold_dsoc_imp.png``, ``fig3_10_threshold_switches.png`` -
  ΔSOC_imp and switches/s over the time- and threshold-hysteresis designs,
  one line per cycle (fig. 3.7-3.10); ``fig3_6_operating_points.png`` - the
  operating points of one run over torque and speed with the threshold line;
* ``report.md`` - our figures beside the thesis's, where they differ and why,
  and the design the study recommends, by the thesis's own criterion.

Everything is a function of the calibration, the plant parameters, the cycles
and the seed: the same arguments give the same numbers.
"""

from __future__ import annotations

import csv
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from dbc.common.units import RAD_S_TO_RPM
from firmware_py.core.calibration import load_calibration
from vehicle_sim.bench.offline import plotstyle as ps
from vehicle_sim.bench.offline.ecu_adapter import ecu_factory
from vehicle_sim.bench.offline.executors import LocalExecutor
from vehicle_sim.bench.studies import chapter3_3 as study_prediction
from vehicle_sim.bench.studies.designs import (
    Job,
    add_improvements,
    appendix_b_table,
    run_jobs,
    setup_text,
    sweep_name,
    with_design,
)
from vehicle_sim.driving.cycles import THESIS_SET, canonical_name, get_cycle
from vehicle_sim.driving.driver import DriverParams
from vehicle_sim.loop.report import plural
from vehicle_sim.loop.runner import run_offline
from vehicle_sim.plant.model import PlantOptions
from vehicle_sim.plant.parameters import load_params

BASIC = [f"BM{i}" for i in range(1, 6)]
TIME = [f"BM{i}" for i in range(6, 13)]        # ΔT = 30, 20, 10, 5, 2, 1, 0 s
THRESHOLD = [f"BM{i}" for i in range(13, 21)]  # (α, β) = (40, 10) ... (0, 0) Nm
ALL = BASIC + TIME + THRESHOLD
PREDICTIVE = ["PRED2", "PRED4", "PRED6"]
PERFECT = ["PERFECT2", "PERFECT4", "PERFECT6"]
REAL_LIFE = ["ftp75", "artemis-urban", "artemis-rural", "artemis-motorway130"]
PRESETS = {
    # §3.2: the direct calibration, ideal clutch (the thesis's appendix B tables).
    "chapter3.2": {"cycles": ["nedc", *REAL_LIFE], "strategies": ["BM1-BM20"], "sync": False},
    # §3.3.3: synchronisation effects and the predictor, on the cycles the thesis trained it on.
    "chapter3.3": {"cycles": REAL_LIFE, "strategies": ["BM2", "BM5", "BM13", *PREDICTIVE, *PERFECT], "sync": True},
}
THESIS_CSV = Path(__file__).resolve().parents[2] / "data" / "thesis" / "appendix_b.csv"
# The thesis's criterion (§3.2.3): energy as good as the suboptimal design, then the fewest switches.
ENERGY_TOLERANCE_PP = 0.5   # mean ΔSOC_imp within this of BM2's
MIN_DT_WANTED_S = 1.0       # "values generally do not fall below 1 s which should be sufficient"


@dataclass
class StudyConfig:
    cycles: list[str] = field(default_factory=lambda: list(THESIS_SET))
    strategies: list[str] = field(default_factory=lambda: list(ALL))
    options: PlantOptions = field(default_factory=lambda: PlantOptions(sync=False, hold_temperatures_c=60.0))
    jobs: int | None = None
    out: Path = Path("study")
    params_path: str | None = None
    ecu_path: str | None = None
    map_path: str | None = None
    predictor_path: str | None = None
    held_out_predictor: bool = True   # PRED<N> on a cycle: the network trained without that cycle
    duration_s: float | None = None
    seed: int = 0
    figures: bool = True
    alphas: tuple[float, ...] = ()  # an α/β sweep of threshold designs TH<α>/<β>, on top of the strategies
    betas: tuple[float, ...] = ()

    @property
    def sweep(self) -> list[str]:
        return [sweep_name(a, b) for a in self.alphas for b in self.betas]


@dataclass
class Study:
    config: StudyConfig
    results: dict[tuple[str, str], dict[str, Any]]
    thesis: dict[tuple[str, str], dict[str, Any]]
    wall_s: float
    files: list[Path] = field(default_factory=list)
    recommended: str | None = None


def load_thesis(path: Path = THESIS_CSV) -> dict[tuple[str, str], dict[str, Any]]:
    out = {}
    with open(path, newline="", encoding="utf-8") as fh:
        for r in csv.DictReader(fh):
            out[(r["cycle"], r["design"])] = {
                "dsoc_pct": float(r["dsoc_pct"]), "dsoc_imp_pct": float(r["dsoc_imp_pct"]),
                "switches": int(r["switches"]), "switches_per_s": float(r["switches_per_s"]),
                "min_dt_s": float(r["min_dt_s"]) if r["min_dt_s"] else None}
    return out


def run(cfg: StudyConfig, progress: bool = True, log=lambda s: print(s, file=sys.stderr), executor=None) -> Study:
    cycles = [canonical_name(c) for c in cfg.cycles]
    for c in cycles:
        get_cycle(c)  # an unknown cycle: CycleError now, not in a worker
    designs = list(dict.fromkeys(cfg.strategies + cfg.sweep + ["BM5"]))  # ΔSOC_imp needs the reference
    jobs = [Job(c, d, cfg.options, cfg.params_path, cfg.ecu_path, cfg.map_path, cfg.duration_s, cfg.seed,
                cfg.predictor_path, cfg.held_out_predictor)
            for c in cycles for d in designs]

    executor = executor or LocalExecutor(cfg.jobs)
    log(f"opener study: {plural(len(designs), 'design')} x {plural(len(cycles), 'cycle')} = "
        f"{plural(len(jobs), 'run')} on {executor.describe()}")
    # On a terminal a live bar; in a log file a line every 30 s, not one per run.
    bar = tqdm(total=len(jobs), unit="run", disable=not progress, file=sys.stderr, dynamic_ncols=True,
               mininterval=0.2 if sys.stderr.isatty() else 30.0)

    def tick(job, m):
        bar.set_postfix_str(f"{job.cycle} {job.design} {m['wall_s']:.1f} s", refresh=False)
        bar.update()

    t0 = time.perf_counter()
    try:
        results = run_jobs(jobs, progress=tick, executor=executor)
    finally:
        bar.close()
    add_improvements(results)
    cfg = StudyConfig(**{**cfg.__dict__, "cycles": cycles,
                         "strategies": [d for d in designs if d not in set(cfg.sweep)]})
    # The thesis's own figures for the same plant model: appendix B for the ideal clutch,
    # its §3.3.3 tables (prediction results) once synchronisation is modelled.
    thesis = study_prediction.load_thesis() if cfg.options.sync else load_thesis()
    return Study(cfg, results, thesis, time.perf_counter() - t0)


# -- writing ---------------------------------------------------------------------------
def write(study: Study) -> list[Path]:
    out = study.config.out
    out.mkdir(parents=True, exist_ok=True)
    files = [_write_csv(study, out / "results.csv")]
    files += _write_cycle_csvs(study, out)
    files.append(_write_tables(study, out / "tables.md"))
    if study.config.figures:
        files += _write_figures(study, out)
    if study_prediction.applies(study):
        files += study_prediction.write(study, out)
    study.recommended = recommend(study)[0]
    files.append(_write_report(study, out / "report.md"))
    study.files = files
    return files


def _write_csv(study: Study, path: Path) -> Path:
    keys = ("dsoc_pct", "dsoc_imp_pct", "switches", "switches_per_s", "min_dt_s")
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["cycle", "design", *keys, "energy_kwh", "distance_km", "duration_s", "wall_s",
                    *(f"thesis_{k}" for k in keys)])
        for (c, d), m in sorted(study.results.items(), key=lambda kv: (kv[0][0], _num(kv[0][1]))):
            t = study.thesis.get((c, d), {}) if study.config.duration_s is None else {}
            w.writerow([c, d, *(m.get(k) for k in keys), m.get("energy_kwh"), m.get("distance_km"),
                        m.get("duration_s"), round(m.get("wall_s", 0.0), 3), *(t.get(k) for k in keys)])
    return path


def _write_cycle_csvs(study: Study, out: Path) -> list[Path]:
    files = []
    for c in study.config.cycles:
        path = out / f"appendix_b_{c}.csv"
        with open(path, "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            designs = [d for d in ALL if (c, d) in study.results]
            w.writerow(["metric", *designs])
            for label, key in (("dSOC_pct", "dsoc_pct"), ("dSOC_imp_pct_vs_BM5", "dsoc_imp_pct"),
                               ("switches", "switches"), ("switches_per_s", "switches_per_s"), ("min_dT_s", "min_dt_s")):
                w.writerow([label, *(study.results[(c, d)].get(key) for d in designs)])
        files.append(path)
    return files


def _num(design: str) -> int:
    if design[2:].isdigit():
        return int(design[2:])
    order = PREDICTIVE + PERFECT
    return 100 + order.index(design) if design in order else 999


def _descriptions(study: Study) -> dict[str, str]:
    cal = load_calibration(study.config.ecu_path, study.config.map_path)
    out = {}
    for d in study.config.strategies:
        c = with_design(cal, d)
        if d in c.ecu.designs:
            out[d] = c.design(d).description
    return out


def _fmt(x, spec: str) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def _write_tables(study: Study, path: Path) -> Path:
    r, cyc = study.results, study.config.cycles
    lines = [f"# Study tables ({setup_text(study.config)})", ""]
    if "nedc" in cyc:
        lines += ["## Table 3.1: NEDC, basic designs", "", appendix_b_table(r, "nedc", BASIC), ""]
    if any((c, "BM1") in r and (c, "BM2") in r for c in cyc):
        lines += ["## Table 3.2: u_f switches, optimal and suboptimal design", "",
                  "| | " + " | ".join(cyc) + " |", "|---|" + "---|" * len(cyc)]
        for d, label in (("BM1", "optimal (BM1)"), ("BM2", "suboptimal (BM2)")):
            lines.append(f"| {label} | " + " | ".join(_fmt(r.get((c, d), {}).get("switches"), "d") for c in cyc) + " |")
        lines.append("")
    for d, title in (("BM2", "Table 3.3: BM2 (suboptimal)"), ("BM13", "Table 3.4: BM13 (α = 40 Nm, β = 10 Nm)")):
        if not all((c, d) in r for c in cyc):
            continue
        lines += [f"## {title}", "", "| | " + " | ".join(cyc) + " |", "|---|" + "---|" * len(cyc)]
        for label, key, spec in (("ΔSOC [%]", "dsoc_pct", ".3f"), ("ΔSOC_imp [% cmp. BM5]", "dsoc_imp_pct", ".2f"),
                                 ("#switches", "switches", "d"), ("#switches/s", "switches_per_s", ".3f"),
                                 ("min ΔT [s]", "min_dt_s", ".3g")):
            lines.append(f"| {label} | " + " | ".join(_fmt(r[(c, d)].get(key), spec) for c in cyc) + " |")
        if d == "BM13" and all((c, "BM2") in r for c in cyc):
            lines.append("| drop of switches vs BM2 [%] | " + " | ".join(
                _fmt(_drop(r[(c, "BM13")]["switches"], r[(c, "BM2")]["switches"]), ".0f") for c in cyc) + " |")
        lines.append("")
    desc = _descriptions(study)
    lines += ["## Appendix B, per cycle", ""]
    for c in cyc:
        for group, name in ((BASIC, "basic designs"), (TIME, "time hysteresis"), (THRESHOLD, "threshold hysteresis")):
            cols = [d for d in group if (c, d) in r]
            if cols:
                lines += [f"### {c}: {name}", "", appendix_b_table(r, c, cols, desc), ""]
    path.write_text("\n".join(lines), encoding="utf-8")
    return path


def _drop(n: int, ref: int) -> float | None:
    """How many fewer switches than ``ref``, in % of ``ref`` (12 -> 6: 50; 12 -> 18: -50)."""
    return (1.0 - n / ref) * 100.0 if ref else None


# -- figures ---------------------------------------------------------------------------
X_TIME = ["30", "20", "10", "5", "2", "1", "0"]                       # ΔT [s] of BM6..BM12
X_THRESHOLD = ["40/10", "30/30", "20/2", "10/10", "10/2", "5/1", "2/2", "0/0"]  # α/β [Nm] of BM13..BM20


def _write_figures(study: Study, out: Path) -> list[Path]:
    import matplotlib  # deferred: matplotlib (with pyplot ~1.6 s to import) only where a figure is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ps.apply(matplotlib)
    files = []
    for group, xlabels, xname, stem, num in (
            (TIME, X_TIME, "time hysteresis ΔT [s]", "time", (7, 8)),
            (THRESHOLD, X_THRESHOLD, "threshold hysteresis α/β [Nm]", "threshold", (9, 10))):
        # the designs of the family this study ran (the chapter-3.3 preset runs BM13 alone)
        ran = [(d, x) for d, x in zip(group, xlabels) if any((c, d) in study.results for c in study.config.cycles)]
        if not ran:
            continue
        group, xlabels = [d for d, _ in ran], [x for _, x in ran]
        for key, ylabel, n, tag in (("dsoc_imp_pct", "ΔSOC_imp [% cmp. BM5]", num[0], "dsoc_imp"),
                                    ("switches_per_s", "u_f switches per second [1/s]", num[1], "switches")):
            fig, ax = plt.subplots(figsize=(8, 4.5))
            for c in study.config.cycles:
                pts = [(i, study.results[(c, d)].get(key)) for i, d in enumerate(group) if (c, d) in study.results]
                if pts:
                    # a value a result lacks (None) is a gap in the line, which matplotlib's types do not allow for
                    ys: list[Any] = [p[1] for p in pts]
                    ax.plot([p[0] for p in pts], ys, marker="o", color=ps.cycle_colour(c), label=c)
            ax.set_xticks(range(len(group)), [f"{d}\n{x}" for d, x in zip(group, xlabels)], fontsize=8)
            ax.set_xlabel(xname)
            ax.set_ylabel(ylabel)
            what = ylabel.split(" [")[0]
            ax.set_title(f"fig. 3.{n}: {what} over the {stem} hysteresis designs" if len(group) > 1 else
                         f"fig. 3.{n}: {what} of {group[0]}, the one {stem} hysteresis design run")
            ax.grid(alpha=0.3)
            ps.legend_outside(ax, title="cycle")
            fig.tight_layout()
            files.append(ps.save(fig, out / f"fig3_{n}_{stem}_{tag}.png"))
    files.append(operating_points_figure(study, out / "fig3_6_operating_points.png"))
    if study.config.sweep:
        files.append(sweep_heatmap(study, out / "sweep_alpha_beta.png"))
    return files


def sweep_table(study: Study, key: str):
    """Mean over the cycles of ``key`` per (α, β): an array [len α, len β]."""
    cfg = study.config
    a = np.full((len(cfg.alphas), len(cfg.betas)), np.nan)
    for i, al in enumerate(cfg.alphas):
        for j, be in enumerate(cfg.betas):
            v = [study.results[(c, sweep_name(al, be))].get(key) for c in cfg.cycles]
            a[i, j] = sum(x or 0.0 for x in v) / len(v)
    return a


def sweep_heatmap(study: Study, path: Path) -> Path:
    """ΔSOC_imp and switches/s over the α/β grid, averaged over the study's cycles."""
    import matplotlib  # deferred: matplotlib (with pyplot ~1.6 s to import) only where a figure is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cfg = study.config
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    for ax, key, title, cmap in ((axes[0], "dsoc_imp_pct", "ΔSOC_imp [% cmp. BM5]", "viridis"),
                                 (axes[1], "switches_per_s", "u_f switches per second", "magma_r")):
        a = sweep_table(study, key)
        im = ax.imshow(a, origin="lower", aspect="auto", cmap=cmap)
        ax.set_xticks(range(len(cfg.betas)), [f"{b:g}" for b in cfg.betas])
        ax.set_yticks(range(len(cfg.alphas)), [f"{x:g}" for x in cfg.alphas])
        ax.set_xlabel("β [Nm] (half-width at n_max)")
        ax.set_ylabel("α [Nm] (half-width at n = 0)")
        ax.set_title(f"{title}, mean over {len(cfg.cycles)} cycles", fontsize=10)
        for i in range(a.shape[0]):
            for j in range(a.shape[1]):
                ax.text(j, i, f"{a[i, j]:.2f}" if key == "dsoc_imp_pct" else f"{a[i, j]:.3f}", ha="center",
                        va="center", fontsize=7, color="k",
                        bbox={"boxstyle": "round,pad=0.15", "fc": "w", "alpha": 0.6, "lw": 0})
        fig.colorbar(im, ax=ax)
    fig.tight_layout()
    return ps.save(fig, path)


def operating_points_figure(study: Study, path: Path, design: str = "BM2") -> Path:
    """Fig. 3.6: the operating points of one run over rear-motor speed and total torque,
    coloured by mode, with the threshold line of the suboptimal design."""
    import matplotlib  # deferred: matplotlib (with pyplot ~1.6 s to import) only where a figure is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt


    cfg = study.config
    cycle_name = "ftp75" if "ftp75" in cfg.cycles else cfg.cycles[0]
    cycle = get_cycle(cycle_name)
    if cfg.duration_s is not None:
        cycle = cycle.truncated(cfg.duration_s)
    cal = load_calibration(cfg.ecu_path, cfg.map_path)
    r = run_offline(cycle, ecu_factory(cal, design), load_params(cfg.params_path), cfg.options,
                    driver=DriverParams(noise_seed=cfg.seed))
    s = r.series
    rpm = np.abs(s["w_r"]) * RAD_S_TO_RPM
    m = s["m_demand"]
    two = s["u_f"] > 1e-6
    ps.apply(matplotlib)
    fig, ax = plt.subplots(figsize=(8, 5))
    ax.scatter(rpm[~two][::5], m[~two][::5], s=2, c=ps.series_colour(0), label="one motor (rear)")
    ax.scatter(rpm[two][::5], m[two][::5], s=2, c=ps.series_colour(1), label="two motors")
    mm = cal.motor_map
    ax.plot(mm.threshold_speed_rpm, mm.threshold_torque_nm, "-", color=ps.REFERENCE, lw=1.5,
            label="threshold line M_threshold(n)")
    ax.set_xlabel("motor speed n [rpm]")
    ax.set_ylabel("total torque demand M_2EM [Nm]")
    ax.set_title(f"fig. 3.6: operating points, {design} on {cycle_name}")
    ax.grid(alpha=0.3)
    ps.legend_outside(ax, markerscale=4)
    fig.tight_layout()
    return ps.save(fig, path)


# -- the report ------------------------------------------------------------------------
def recommend(study: Study) -> tuple[str | None, str]:
    """The thesis's criterion: among the hysteresis designs whose mean ΔSOC_imp is within
    ENERGY_TOLERANCE_PP of the suboptimal design's, the fewest switches per second over
    all cycles; a min ΔT of at least MIN_DT_WANTED_S on every cycle breaks near-ties."""
    r, cyc = study.results, study.config.cycles
    cand = [d for d in TIME + THRESHOLD + study.config.sweep
            if all((c, d) in r for c in cyc) and d not in ("BM12", "BM20", "TH0/0")]
    if not cand or not all((c, "BM2") in r for c in cyc):
        return None, "not enough designs in this study to recommend one (needs BM2 and hysteresis designs on every cycle)"

    def mean(d, key):
        return sum(r[(c, d)].get(key) or 0.0 for c in cyc) / len(cyc)

    ref = mean("BM2", "dsoc_imp_pct")
    ok = [d for d in cand if mean(d, "dsoc_imp_pct") >= ref - ENERGY_TOLERANCE_PP]
    if not ok:
        return None, f"no hysteresis design stays within {ENERGY_TOLERANCE_PP} pp of BM2's energy"

    def min_dt(d):
        v = [r[(c, d)].get("min_dt_s") for c in cyc]
        return min((x for x in v if x is not None), default=math.inf)

    best = min(ok, key=lambda d: (mean(d, "switches_per_s"), -min_dt(d)))
    why = (f"{best}: mean ΔSOC_imp {mean(best, 'dsoc_imp_pct'):.2f} % against BM2's {ref:.2f} % "
           f"(within {ENERGY_TOLERANCE_PP} pp), the fewest switches of the designs that are "
           f"({mean(best, 'switches_per_s'):.4f} /s against BM2's {mean('BM2', 'switches_per_s'):.4f} /s), "
           f"min ΔT {min_dt(best):.2f} s" + (" (below the 1 s the thesis deems sufficient: combine it with a "
                                              "minimum time, BM13T)" if min_dt(best) < MIN_DT_WANTED_S else ""))
    return best, why


def _write_report(study: Study, path: Path) -> Path:
    r, th, cyc = study.results, study.thesis, study.config.cycles
    full = study.config.duration_s is None
    lines = ["# Calibration study of chapter 3", "",
             f"Set-up: {setup_text(study.config)}. {len(r)} runs in {study.wall_s:.0f} s "
             f"(median {_median([m['wall_s'] for m in r.values()]):.1f} s a run).", ""]
    if full and any(k in th for k in r):
        lines += ["## Our figures beside the thesis's (appendix B)", "",
                  "| cycle | design | ΔSOC_imp ours | thesis | #switches ours | thesis | min ΔT ours | thesis |",
                  "|---|---|---|---|---|---|---|---|"]
        for c in cyc:
            for d in ("BM1", "BM2", "BM3", "BM4", "BM6", "BM9", "BM13", "BM16", "BM19", *PREDICTIVE, "PERFECT4"):
                if (c, d) in r and (c, d) in th:
                    m, t = r[(c, d)], th[(c, d)]
                    lines.append(f"| {c} | {d} | {_fmt(m.get('dsoc_imp_pct'), '.2f')} | {_fmt(t['dsoc_imp_pct'], '.2f')} | "
                                 f"{m.get('switches')} | {t['switches']} | {_fmt(m.get('min_dt_s'), '.3g')} | "
                                 f"{_fmt(t['min_dt_s'], '.3g')} |")
        lines += ["", "Where they differ, and why:", "",
                  "- The Urban, Extraurban and Highway cycles of the thesis are AVL's and not public; the Artemis "
                  "cycles stand in for them, so those rows compare designs, not numbers.",
                  "- Our plant is a physical model fitted to the thesis's NEDC and FTP-75 results (docs/plant.md), "
                  "not the AVL CRUISE model: ΔSOC differs by a few per cent, and with it ΔSOC_imp.",
                  "- Switch counts depend on how often the demand crosses the threshold line: our driver is a PI "
                  "controller with a small pedal jitter (docs/plant.md), the thesis's a CRUISE driver; the "
                  "ordering of the designs is what carries over.",
                  *(["- BM3 (front motor only) costs more here than in the thesis: the rear motor has no clutch and "
                     "spins along, with its iron and friction losses, while the front drives (and recuperation stays "
                     "on the rear, §3.2); in BM4 the front motor is declutched and costs nothing."]
                    if any(d == "BM3" for _, d in r) and study.config.options.idle_losses else []),
                  # The thesis set-up charges a motor at zero torque nothing (eq. 3.4): BM3 = BM4 there.
                  *(["- The thesis set-up (docs/thesis_setup.md): a motor given no torque draws nothing (eq. 3.4), "
                     "so BM3 = BM4 wherever both can drive the cycle; the differences left are the efficiency map's "
                     "and the driver's."]
                    if not study.config.options.idle_losses else []),
                  *(["- A time-hysteresis or predictive design can switch sooner than its ΔT (or N) where one motor "
                     "alone cannot deliver the demand: the ECU then closes the front clutch regardless "
                     "(docs/firmware.md), often on a motorway cycle, so its min ΔT falls below ΔT."]
                    if any(d in TIME or d in PREDICTIVE for _, d in r) else []), ""]
    if all((c, d) in r for c in cyc for d in ("BM2", "BM13")):
        lines += ["## BM13 against BM2 (tables 3.3 and 3.4)", "",
                  "| cycle | ΔSOC_imp BM2 | BM13 | #switches BM2 | BM13 | drop | thesis drop |", "|---|---|---|---|---|---|---|"]
        for c in cyc:
            a, b = r[(c, "BM2")], r[(c, "BM13")]
            tdrop = _drop(th[(c, "BM13")]["switches"], th[(c, "BM2")]["switches"]) if (c, "BM2") in th and full else None
            lines.append(f"| {c} | {a['dsoc_imp_pct']:.2f} | {b['dsoc_imp_pct']:.2f} | {a['switches']} | {b['switches']} | "
                         f"{_pct(_drop(b['switches'], a['switches']))} | {_pct(tdrop)} |")
        lines.append("")
    lines += study_prediction.report_lines(study)
    best, why = recommend(study)
    lines += ["## Recommendation", "", f"Criterion (the thesis's, §3.2.3): energy within {ENERGY_TOLERANCE_PP} pp of "
              "the suboptimal design's on average over the cycles, then the fewest switches; min ΔT ≥ 1 s preferred.", "",
              f"**{why}**" if best else why, ""]
    if best:
        lines.append("The thesis recommends BM13 (α = 40 Nm, β = 10 Nm). "
                     + ("This study agrees." if best == "BM13" else
                        f"This study prefers {best}; see the tables for the margin between the two."))
    lines += ["", "Files: " + ", ".join(p.name for p in sorted(study.config.out.iterdir()) if p.is_file())]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{x:.0f} %"


def _median(xs: list[float]) -> float:
    xs = sorted(xs)
    return xs[len(xs) // 2] if xs else math.nan


def summary_text(study: Study) -> str:
    r = study.results
    walls = [m["wall_s"] for m in r.values()]
    lines = [f"opener study: {len(r)} runs in {study.wall_s:.1f} s (per run: median {_median(walls):.1f} s, "
             f"max {max(walls):.1f} s); {setup_text(study.config)}"]
    cyc = study.config.cycles
    if all((c, "BM2") in r and (c, "BM13") in r for c in cyc):
        lines.append("  " + "; ".join(f"{c}: BM2 {r[(c, 'BM2')]['switches']} -> BM13 {r[(c, 'BM13')]['switches']} switches"
                                      for c in cyc))
    _best, why = recommend(study)
    lines.append(f"  recommended: {why}")
    lines.append(f"  written to {study.config.out}: " + ", ".join(p.name for p in study.files))
    return "\n".join(lines)
