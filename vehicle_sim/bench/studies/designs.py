"""Run torque-split designs on cycles (software in the loop) and tabulate them like appendix B."""

from __future__ import annotations

import dataclasses
import functools
import os
import re
from dataclasses import dataclass
from typing import Any

from firmware_py.core.calibration import Design, load_calibration
from vehicle_sim.bench.offline.ecu_adapter import ecu_factory
from vehicle_sim.bench.offline.executors import LocalExecutor
from vehicle_sim.bench.offline.simulate import policy_factory
from vehicle_sim.bench.studies.predictor_data import DT, record_trace
from vehicle_sim.driving.cycles import get_cycle
from vehicle_sim.driving.driver import DriverParams
from vehicle_sim.loop.metrics import improvement_pct
from vehicle_sim.loop.runner import run_offline
from vehicle_sim.plant.model import PlantOptions
from vehicle_sim.plant.parameters import load_params

ORACLE = "oracle"


@dataclass(frozen=True)
class Job:
    cycle: str
    design: str               # a calibration design, or "oracle" for the bench's plant oracle
    options: PlantOptions
    params_path: str | None = None
    ecu_path: str | None = None
    map_path: str | None = None
    duration_s: float | None = None   # drive only the first S seconds
    seed: int = 0                     # the driver's pedal-jitter seed: the same seed, the same numbers
    predictor_path: str | None = None
    held_out_predictor: bool = True   # predictive designs use the network trained without this cycle, if any


SWEEP_RE = re.compile(r"TH(\d+(?:\.\d+)?)/(\d+(?:\.\d+)?)")  # a threshold design off the grid: TH<α>/<β> (Nm)


PERFECT_RE = re.compile(r"PERFECT(\d+(?:\.\d+)?)")  # the perfect-prediction oracle of §3.3.3, horizon N s


def sweep_name(alpha: float, beta: float) -> str:
    return f"TH{alpha:g}/{beta:g}"


def with_design(cal, name: str):
    """The calibration, with the swept threshold-hysteresis design ``TH<α>/<β>`` added (eq. 3.6/3.7)."""
    m, p = SWEEP_RE.fullmatch(name), PERFECT_RE.fullmatch(name)
    if m is not None:
        a, b = float(m.group(1)), float(m.group(2))
        d = Design(name, "threshold", f"threshold hysteresis α={a:g} Nm, β={b:g} Nm (sweep)", alpha_nm=a, beta_nm=b)
    elif p is not None:
        h = float(p.group(1))
        d = Design(name, "predictive", f"perfect prediction, N = {h:g} s (oracle)", horizon_s=h)
    else:
        return cal
    return dataclasses.replace(cal, ecu=dataclasses.replace(cal.ecu, designs={**cal.ecu.designs, name: d}))


def run_job(job: Job) -> tuple[Job, dict[str, Any]]:
    params = load_params(job.params_path)
    if job.design == ORACLE:
        factory = policy_factory("oracle")
    else:
        cal = with_design(_calibration(job.ecu_path, job.map_path, job.predictor_path,
                                       _stamps(job.ecu_path, job.map_path, job.predictor_path)), job.design)
        factory = ecu_factory(cal, job.design, _predict_for(job, cal))

    cycle = get_cycle(job.cycle)
    if job.duration_s is not None:
        cycle = cycle.truncated(job.duration_s)
    r = run_offline(cycle, factory, params, job.options, driver=DriverParams(noise_seed=job.seed))
    m = dict(r.metrics)
    m["wall_s"] = r.wall_s
    m["design"] = job.design
    return job, m


@functools.lru_cache(maxsize=4)
def _calibration(ecu_path, map_path, predictor_path, _stamps) -> Any:
    """The calibration files, loaded once per worker process (they took ~0.3 s a run, a tenth of a
    NEDC run's loop); ``_stamps`` makes a file changed since a new one. The Calibration is frozen
    and every run takes its own design from it (with_design), so runs share it safely."""
    return load_calibration(ecu_path, map_path, predictor_path)


def _stamps(*paths) -> tuple:
    """(mtime, size) of each given file (None: the package's own, which do not change under a run)."""
    out = []
    for p in paths:
        try:
            st = os.stat(p) if p is not None else None
        except OSError:
            st = None  # load_calibration reports it, in one line
        out.append(None if st is None else (st.st_mtime_ns, st.st_size))
    return tuple(out)


def _predict_for(job: Job, cal):
    """The δ_p source of a predictive job: the oracle for PERFECT<N>; for a calibrated
    predictive design the network that never saw this cycle, where the file has one
    (an honest test, as the thesis's leave-one-cycle-out); else the ECU's own."""
    design = cal.design(job.design)
    if design.kind != "predictive":
        return None
    if PERFECT_RE.fullmatch(job.design):
        return perfect_predictor(job, design.horizon_s)
    if job.held_out_predictor and cal.predictors is not None and \
            (design.horizon_s, job.cycle) in cal.predictors.networks:
        net = cal.predictors.network(design.horizon_s, job.cycle)
        return lambda x, now, to_two, _f=net.delta_p: _f(x)
    return None


def perfect_predictor(job: Job, horizon_s: float):
    """δ_p from the future itself: the suboptimal requests of a reference run of the same cycle,
    seed and plant (the driver's pedal hardly depends on the split), eq. 3.8-3.10 over N."""
    ref = record_trace(job.cycle, job.seed, job.options, job.params_path, job.ecu_path, job.map_path,
                       job.duration_s)
    two = ref.two
    n = int(round(horizon_s / DT))

    def predict(x, now, to_two):
        j = int(round(now / DT))
        window = two[j:j + n]
        if len(window) == 0:
            return 1.0
        alpha = int(window.sum()) if to_two else len(window) - int(window.sum())
        return 1.0 if alpha > len(window) - alpha else 0.0

    return predict


def run_jobs(jobs: list[Job], workers: int | None = None, progress=None,
             executor=None) -> dict[tuple[str, str], dict[str, Any]]:
    """Every job through ``executor`` (default: local processes over the machine's cores);
    results keyed (cycle, design)."""
    ex = executor or LocalExecutor(workers)
    # Longest first (whole FTP-75s before NEDCs): the last worker is not left with a long run.
    order = sorted(jobs, key=lambda j: -(j.duration_s or get_cycle(j.cycle).duration_s))
    out: dict[tuple[str, str], dict[str, Any]] = {}
    for job, m in ex.map_unordered(run_job, order):
        out[(job.cycle, job.design)] = m
        if progress:
            progress(job, m)
    return out


def add_improvements(results: dict[tuple[str, str], dict[str, Any]], reference: str = "BM5") -> None:
    """ΔSOC_imp against the reference design on the same cycle (in place)."""
    for (cyc, _des), m in results.items():
        ref = results.get((cyc, reference))
        if ref is not None:
            m["dsoc_imp_pct"] = improvement_pct(m["dsoc_pct"], ref["dsoc_pct"])


def _fmt(x, spec):
    return "-" if x is None else format(x, spec)


def appendix_b_table(results, cycle: str, designs: list[str], descriptions: dict[str, str] | None = None) -> str:
    """Markdown table in the shape of appendix B: designs as columns, metrics as rows."""
    descriptions = descriptions or {}
    cols = [d for d in designs if (cycle, d) in results]
    dur = next((results[(cycle, d)].get("duration_s") for d in cols if results[(cycle, d)].get("duration_s")), None)
    head = f"{cycle} ({(dur or get_cycle(cycle).duration_s):.0f} s)"
    lines = [f"| {head} | " + " | ".join(f"{d}" + (f" ({descriptions[d]})" if d in descriptions else "") for d in cols) + " |",
             "|---|" + "---|" * len(cols)]
    rows = [("ΔSOC [%]", "dsoc_pct", ".4f"), ("ΔSOC_imp [% cmp. BM5]", "dsoc_imp_pct", ".2f"),
            ("#switches", "switches", "d"), ("#switches/s", "switches_per_s", ".4f"), ("min ΔT [s]", "min_dt_s", ".2f")]
    for label, key, spec in rows:
        lines.append(f"| {label} | " + " | ".join(_fmt(results[(cycle, d)].get(key), spec) for d in cols) + " |")
    return "\n".join(lines)


def setup_text(cfg) -> str:
    """The set-up of a study (its ``StudyConfig``) in words, for the titles of its tables and reports."""
    o = cfg.options
    # The physical set-up's words stay as they were: its reports must not change.
    parts = [] if o.setup == "physical" else [f"{o.setup} set-up (docs/thesis_setup.md)"]
    parts += ["clutch synchronisation on" if o.sync else "ideal clutch (no synchronisation)",
             f"temperatures held at {o.hold_temperatures_c:g} °C" if o.hold_temperatures_c is not None
             else "thermal plant running"]
    if cfg.duration_s is not None:
        parts.append(f"first {cfg.duration_s:g} s of each cycle")
    parts.append(f"seed {cfg.seed}")
    return ", ".join(parts)
