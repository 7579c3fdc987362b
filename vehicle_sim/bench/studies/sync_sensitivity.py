"""``opener study --preset sync-sensitivity``: where, if anywhere, the thesis's ordering of
the designs of §3.3.3 and ch. 5 appears when a synchronisation takes longer or costs more.

The thesis's central claim for the predictor (§3.3, fig. 3.18, tables 3.6-3.8) and for
BM13 on the test track (ch. 5, table 5.2) is that a synchronisation of the decoupled
front motor costs enough that avoiding one pays. Our plant models that synchronisation
(vehicle_sim/plant/clutch.py): the front rotor runs down on its own drag while open;
a close request spins it back to axle speed under speed control (at most
``sync_torque_nm``), the slip must stay below ``sync_tolerance_rad_s`` for
``sync_settle_time_s``, then the teeth travel for ``engage_time_s``; until then the
front takes no torque and the rear carries the whole demand, at a poorer operating
point. With the shipped parameters that takes ~0.45 s (thesis: "around 500 ms") and
costs 0.05-0.1 Wh, and the predictor gains little.

This study varies the two things the thesis does not quantify, on a grid:

* the time from a synchronised rotor to torque, ``sync_settle_time_s + engage_time_s``
  (the settle time kept, the engage time changed): how long the rear works alone;
* ``sync_power_w``, a power drawn on top while synchronising and engaging: a cost that
  a richer model than ours (the actuator, the thesis's AVL CRUISE model) might charge.

At every grid point it runs the chapter-3.3 table (BM2, BM13, PRED4, PERFECT4 and the
BM5 reference on the four real-life cycles, temperatures held at 60 °C) and course 2
of ch. 5 (BM5, BM2, BM13, the same three seeded drivers each, thermal plant) and sets
each design's gain over BM2 beside the thesis's.
"""

from __future__ import annotations

import csv
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from dbc.common.tomlfile import parse_toml
from vehicle_sim.bench.offline import plotstyle as ps
from vehicle_sim.bench.offline.ecu_adapter import ecu_factory
from vehicle_sim.bench.offline.executors import LocalExecutor
from vehicle_sim.bench.studies import chapter3_3
from vehicle_sim.bench.studies.designs import Job, _calibration, _stamps, run_job
from vehicle_sim.bench.studies.track_report import THESIS as THESIS_TRACK
from vehicle_sim.driving.courses import CourseRun, TrackVariation, get_course
from vehicle_sim.driving.cycles import get_cycle
from vehicle_sim.loop.metrics import improvement_pct
from vehicle_sim.loop.runner import run_offline
from vehicle_sim.plant.model import PlantOptions
from vehicle_sim.plant.parameters import DEFAULT_PARAMS, load_params, params_from_dict

CYCLES = ["ftp75", "artemis-urban", "artemis-rural", "artemis-motorway130"]
CYCLE_DESIGNS = ["BM5", "BM2", "BM13", "PRED4", "PERFECT4"]
COMPARED = ["PERFECT4", "PRED4", "BM13"]      # each against BM2, as the thesis's tables 3.6-3.8
COURSE = "2"
COURSE_DESIGNS = ["BM5", "BM2", "BM13"]
COURSE_SEEDS = (1, 2, 3)                      # the paired drivers of docs/track
TO_TORQUE_S = (0.45, 1.0, 2.0)                # settle + engage; the shipped plant: 0.10 + 0.35
SYNC_POWER_W = (0.0, 3000.0, 10000.0)
CYCLE_OPTIONS = PlantOptions(sync=True, hold_temperatures_c=60.0)   # the thesis's §3.3.3 set-up
COURSE_OPTIONS = PlantOptions(sync=True)                            # as the track runs: thermal plant


@dataclass
class SensitivityConfig:
    out: Path
    cycles: list[str] = field(default_factory=lambda: list(CYCLES))
    to_torque_s: tuple[float, ...] = TO_TORQUE_S
    sync_power_w: tuple[float, ...] = SYNC_POWER_W
    course: str | None = COURSE
    params_path: str | None = None
    ecu_path: str | None = None
    map_path: str | None = None
    predictor_path: str | None = None
    duration_s: float | None = None
    seed: int = 0
    jobs: int | None = None
    figures: bool = True


@dataclass(frozen=True)
class CourseJob:
    point: tuple[float, float]
    course: str
    design: str
    seed: int
    params_path: str
    ecu_path: str | None
    map_path: str | None
    duration_s: float | None


def point_params(base: Path, to_torque_s: float, sync_power_w: float, out: Path) -> Path:
    """A parameter file for one grid point: the base file with the engage time and the sync
    power of the point (the settle time kept). Refuses a time shorter than the settle time."""
    raw = base.read_bytes()
    data = parse_toml(raw, str(base), ValueError)
    settle = float(data["clutch"]["sync_settle_time_s"])
    engage = to_torque_s - settle
    if engage <= 0.0:
        raise ValueError(f"a time to torque of {to_torque_s:g} s is not above the settle time {settle:g} s")
    data["clutch"]["engage_time_s"] = engage
    data["clutch"]["sync_power_w"] = sync_power_w
    params_from_dict(data, source=str(base))  # out of range: the loader's one line, before any run
    path = out / f"params_t{to_torque_s:g}s_p{sync_power_w:g}W.toml"
    text = raw.decode("utf-8")
    lines = []
    section = None
    for line in text.splitlines():
        s = line.strip()
        if s.startswith("[") and s.endswith("]"):
            section = s[1:-1]
        key = s.split("=", 1)[0].strip() if "=" in s and not s.startswith("#") else None
        if section == "clutch" and key in ("engage_time_s", "sync_power_w"):
            continue
        lines.append(line)
        if s == "[clutch]":
            lines.append(f"engage_time_s = {engage!r}    # sync-sensitivity grid point")
            lines.append(f"sync_power_w = {sync_power_w!r}    # sync-sensitivity grid point")
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    load_params(path)
    return path


def _run(item) -> tuple[Any, dict[str, Any]]:
    if isinstance(item, tuple):          # (grid point, Job) of a cycle
        point, job = item
        _, m = run_job(job)
        return (point, job.cycle, job.design, None), m
    cal = _calibration(item.ecu_path, item.map_path, None, _stamps(item.ecu_path, item.map_path, None))
    drive = CourseRun(get_course(item.course), TrackVariation(seed=item.seed))
    if item.duration_s is not None:
        drive = drive.truncated(item.duration_s)
    r = run_offline(drive, ecu_factory(cal, item.design), load_params(item.params_path), COURSE_OPTIONS)
    m = dict(r.metrics)
    m["wall_s"] = r.wall_s
    return (item.point, f"course{item.course}", item.design, item.seed), m


@dataclass
class Sensitivity:
    config: SensitivityConfig
    runs: dict[tuple, dict[str, Any]]      # (point, cycle, design, seed or None) -> metrics
    wall_s: float

    @property
    def points(self) -> list[tuple[float, float]]:
        return [(t, p) for t in self.config.to_torque_s for p in self.config.sync_power_w]

    def cycle_imp(self, point, cycle: str, design: str) -> float:
        """ΔSOC_imp % of a design against BM5 on a cycle."""
        return improvement_pct(self.runs[(point, cycle, design, None)]["dsoc_pct"],
                               self.runs[(point, cycle, "BM5", None)]["dsoc_pct"])

    def course_imp(self, point, design: str) -> float:
        """Energy improvement % against BM5 on the course, each driver against itself, averaged."""
        c = f"course{self.config.course}"
        return float(np.mean([improvement_pct(self.runs[(point, c, design, s)]["energy_kwh"],
                                              self.runs[(point, c, "BM5", s)]["energy_kwh"]) for s in COURSE_SEEDS]))

    def wh_per_sync(self, point) -> float:
        """Mean energy of one synchronisation of BM2 over the cycles (sync_kwh / syncs)."""
        kwh = sum(self.runs[(point, c, "BM2", None)]["sync_kwh"] for c in self.config.cycles)
        n = sum(self.runs[(point, c, "BM2", None)]["syncs"] for c in self.config.cycles)
        return 1000.0 * kwh / n if n else float("nan")


def thesis_gains() -> dict[tuple[str, str], float]:
    """The thesis's gain over BM2 (pp of ΔSOC_imp) per (cycle, design), and course 2's BM13."""
    th = chapter3_3.load_thesis()
    out = {(c, d): th[(c, d)]["dsoc_imp_pct"] - th[(c, "BM2")]["dsoc_imp_pct"]
           for c in CYCLES for d in COMPARED if (c, d) in th}
    t2 = THESIS_TRACK["course2"]
    bm13, bm2 = t2["BM13"][1], t2["BM2"][1]
    assert bm13 is not None and bm2 is not None  # table 5.2 gives both (only BM5's, the reference, is None)
    out[("course2", "BM13")] = bm13 - bm2
    return out


def run(cfg: SensitivityConfig, progress: bool = True, log=lambda s: print(s, file=sys.stderr),
        executor=None) -> Sensitivity:
    for c in cfg.cycles:
        get_cycle(c)
    cfg.out.mkdir(parents=True, exist_ok=True)
    base = Path(cfg.params_path) if cfg.params_path else DEFAULT_PARAMS
    grid_dir = cfg.out / "params"
    grid_dir.mkdir(exist_ok=True)
    items: list[Any] = []
    for t in cfg.to_torque_s:
        for p in cfg.sync_power_w:
            path = str(point_params(base, t, p, grid_dir))
            for c in cfg.cycles:
                for d in CYCLE_DESIGNS:
                    items.append(((t, p), Job(c, d, CYCLE_OPTIONS, path, cfg.ecu_path, cfg.map_path, cfg.duration_s,
                                              cfg.seed, cfg.predictor_path)))
            if cfg.course:
                for d in COURSE_DESIGNS:
                    for s in COURSE_SEEDS:
                        items.append(CourseJob((t, p), cfg.course, d, s, path, cfg.ecu_path, cfg.map_path,
                                               cfg.duration_s))
    # Longest first, so that the last worker is not left with a whole FTP-75.
    items.sort(key=lambda it: -(get_cycle(it[1].cycle).duration_s if isinstance(it, tuple) else 200.0))
    executor = executor or LocalExecutor(cfg.jobs)
    log(f"opener study --preset sync-sensitivity: {len(cfg.to_torque_s)} x {len(cfg.sync_power_w)} grid points, "
        f"{len(items)} runs on {executor.describe()}")
    bar = tqdm(total=len(items), unit="run", disable=not progress, file=sys.stderr, dynamic_ncols=True,
               mininterval=0.2 if sys.stderr.isatty() else 30.0)
    t0 = time.perf_counter()
    runs: dict[tuple, dict[str, Any]] = {}
    try:
        for key, m in executor.map_unordered(_run, items):
            runs[key] = m
            bar.update()
    finally:
        bar.close()
    return Sensitivity(cfg, runs, time.perf_counter() - t0)


# -- writing ---------------------------------------------------------------------------

def _agreement(s: Sensitivity, point, thesis) -> tuple[int, int]:
    """How many of the thesis's signs of a gain over BM2 our plant reproduces at ``point``."""
    hit = n = 0
    for c in s.config.cycles:
        for d in COMPARED:
            if (c, d) in thesis:
                n += 1
                hit += (s.cycle_imp(point, c, d) - s.cycle_imp(point, c, "BM2") > 0) == (thesis[(c, d)] > 0)
    if s.config.course == COURSE:
        n += 1
        hit += (s.course_imp(point, "BM13") - s.course_imp(point, "BM2") > 0) == (thesis[("course2", "BM13")] > 0)
    return hit, n


def tables_text(s: Sensitivity) -> str:
    cfg, thesis = s.config, thesis_gains()
    whole = cfg.duration_s is None
    lines = ["# Synchronisation sensitivity (§3.3.3, ch. 5)", "",
             "Gain of each design over the suboptimal design BM2, in points of ΔSOC_imp (cycles: temperatures "
             "held at 60 °C; course 2: energy, three paired drivers, thermal plant), at every grid point: "
             "*time to torque* = settle + engage time after the rotor is synchronised (shipped 0.45 s), "
             "*sync power* = power drawn on top while synchronising and engaging (shipped 0 W). "
             "Wh/sync is the mean energy of one of BM2's synchronisations over the cycles. "
             + ("" if whole else f"First {cfg.duration_s:g} s of each drive: not comparable with the thesis."), ""]
    cols = [(c, d) for c in cfg.cycles for d in COMPARED]
    head = "| time to torque [s] | sync power [kW] | Wh/sync | " + " | ".join(f"{c} {d}" for c, d in cols)
    sep = "|---|---|---|" + "---|" * len(cols)
    if cfg.course:
        head += f" | course {cfg.course} BM13"
        sep += "---|"
    lines += [head + " | signs as thesis |", sep + "---|"]
    if whole:
        row = "| thesis | | | " + " | ".join(f"{thesis[k]:+.2f}" if k in thesis else "-" for k in cols)
        if cfg.course:
            row += f" | {thesis[('course2', 'BM13')]:+.2f}"
        lines.append(row + " | |")
    for point in s.points:
        t, p = point
        cells = [f"{s.cycle_imp(point, c, d) - s.cycle_imp(point, c, 'BM2'):+.2f}" for c, d in cols]
        row = f"| {t:g} | {p / 1000:g} | {s.wh_per_sync(point):.2f} | " + " | ".join(cells)
        if cfg.course:
            row += f" | {s.course_imp(point, 'BM13') - s.course_imp(point, 'BM2'):+.2f}"
        hit, n = _agreement(s, point, thesis)
        lines.append(row + f" | {hit}/{n} |")
    lines += ["", f"{len(s.runs)} runs in {s.wall_s:.0f} s."]
    return "\n".join(lines) + "\n"


def _write_csv(s: Sensitivity, path: Path) -> Path:
    keys = ("dsoc_pct", "energy_kwh", "switches", "syncs", "sync_kwh", "distance_km", "duration_s")
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["to_torque_s", "sync_power_w", "drive", "design", "driver_seed", *keys])
        for (point, drive, design, seed), m in sorted(s.runs.items(), key=lambda kv: (kv[0][0], kv[0][1], kv[0][2],
                                                                                      kv[0][3] or 0)):
            w.writerow([point[0], point[1], drive, design, "" if seed is None else seed, *(m.get(k) for k in keys)])
    return path


def _figure(s: Sensitivity, path: Path) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cfg, thesis = s.config, thesis_gains()
    over = cfg.cycles[0] if len(cfg.cycles) == 1 else f"mean of {len(cfg.cycles)} cycles"
    # (title, gain at a point, the thesis's gain); the gains np.mean's numpy floats or a float, which no one type holds
    panels: list[tuple[str, Callable[[Any], Any], Any]] = [(f"PERFECT4 − BM2, {over}",
               lambda pt: np.mean([s.cycle_imp(pt, c, "PERFECT4") - s.cycle_imp(pt, c, "BM2") for c in cfg.cycles]),
               np.mean([thesis[(c, "PERFECT4")] for c in cfg.cycles if (c, "PERFECT4") in thesis])),
              (f"BM13 − BM2, {over}",
               lambda pt: np.mean([s.cycle_imp(pt, c, "BM13") - s.cycle_imp(pt, c, "BM2") for c in cfg.cycles]),
               np.mean([thesis[(c, "BM13")] for c in cfg.cycles if (c, "BM13") in thesis]))]
    if cfg.course:
        panels.append((f"course {cfg.course}: BM13 − BM2", lambda pt: s.course_imp(pt, "BM13") - s.course_imp(pt, "BM2"),
                       thesis[("course2", "BM13")]))
    ps.apply(matplotlib)
    fig, axes = plt.subplots(1, len(panels), figsize=(4.6 * len(panels), 4.0), squeeze=False)
    ts, pw = list(cfg.to_torque_s), [p / 1000 for p in cfg.sync_power_w]
    for ax, (title, f, th) in zip(axes[0], panels):
        z = np.array([[f((t, p * 1000)) for p in pw] for t in ts])
        lim = max(abs(z).max(), abs(th), 0.05)
        im = ax.imshow(z, origin="lower", cmap="RdBu", vmin=-lim, vmax=lim, aspect="auto")
        for i in range(len(ts)):
            for j in range(len(pw)):
                ax.text(j, i, f"{z[i, j]:+.2f}", ha="center", va="center", fontsize=9,
                        color="white" if abs(z[i, j]) > 0.6 * lim else "black")
        ax.set_xticks(range(len(pw)), [f"{p:g}" for p in pw])
        ax.set_yticks(range(len(ts)), [f"{t:g}" for t in ts])
        ax.set_xlabel(ps.label("sync power", "kW"))
        ax.set_ylabel(ps.label("time to torque", "s"))
        ax.set_title(f"{title}\n(thesis {th:+.2f})", fontsize=10)
        fig.colorbar(im, ax=ax, label=ps.label("gain over BM2", "pp of ΔSOC_imp"))
    fig.tight_layout()
    return ps.save(fig, path)


def write(s: Sensitivity) -> list[Path]:
    out = s.config.out
    files = [_write_csv(s, out / "sync_sensitivity.csv")]
    p = out / "sync_sensitivity.md"
    p.write_text(tables_text(s), encoding="utf-8")
    files.append(p)
    if s.config.figures:
        files.append(_figure(s, out / "fig_sync_sensitivity.png"))
    return files
