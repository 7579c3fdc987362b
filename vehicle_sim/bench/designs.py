"""Run torque-split designs on cycles (software in the loop) and tabulate them like appendix B."""

from __future__ import annotations

import dataclasses
import os
import re
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from typing import Any, Iterable

from ..cycles import get_cycle
from ..parameters import load_params
from ..plant import PlantOptions
from .metrics import improvement_pct
from .runner import run_offline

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


SWEEP_RE = re.compile(r"TH(\d+(?:\.\d+)?)/(\d+(?:\.\d+)?)")  # a threshold design off the grid: TH<α>/<β> (Nm)


def sweep_name(alpha: float, beta: float) -> str:
    return f"TH{alpha:g}/{beta:g}"


def with_design(cal, name: str):
    """The calibration, with the swept threshold-hysteresis design ``TH<α>/<β>`` added (eq. 3.6/3.7)."""
    m = SWEEP_RE.fullmatch(name)
    if m is None:
        return cal
    from firmware_py.calibration import Design

    a, b = float(m.group(1)), float(m.group(2))
    d = Design(name, "threshold", f"threshold hysteresis α={a:g} Nm, β={b:g} Nm (sweep)", alpha_nm=a, beta_nm=b)
    return dataclasses.replace(cal, ecu=dataclasses.replace(cal.ecu, designs={**cal.ecu.designs, name: d}))


def run_job(job: Job) -> tuple[Job, dict[str, Any]]:
    from .ecu_adapter import ecu_factory
    from .simulate import policy_factory
    from firmware_py.calibration import load_calibration

    params = load_params(job.params_path)
    if job.design == ORACLE:
        factory = policy_factory("oracle")
    else:
        factory = ecu_factory(with_design(load_calibration(job.ecu_path, job.map_path), job.design), job.design)
    from ..driver import DriverParams

    cycle = get_cycle(job.cycle)
    if job.duration_s is not None:
        cycle = cycle.truncated(job.duration_s)
    r = run_offline(cycle, factory, params, job.options, driver=DriverParams(noise_seed=job.seed))
    m = dict(r.metrics)
    m["wall_s"] = r.wall_s
    m["design"] = job.design
    return job, m


def run_jobs(jobs: list[Job], workers: int | None = None, progress=None) -> dict[tuple[str, str], dict[str, Any]]:
    """Every job, in parallel over the machine's cores; results keyed (cycle, design)."""
    workers = workers or os.cpu_count() or 1
    out: dict[tuple[str, str], dict[str, Any]] = {}
    if workers <= 1:
        it: Iterable = map(run_job, jobs)
        for job, m in it:
            out[(job.cycle, job.design)] = m
            if progress:
                progress(job, m)
        return out
    with ProcessPoolExecutor(min(workers, len(jobs))) as ex:
        # Longest first (whole FTP-75s before NEDCs): the last worker is not left with a long run.
        order = sorted(jobs, key=lambda j: -(j.duration_s or get_cycle(j.cycle).duration_s))
        for fut in as_completed([ex.submit(run_job, j) for j in order]):
            job, m = fut.result()
            out[(job.cycle, job.design)] = m
            if progress:
                progress(job, m)
    return out


def add_improvements(results: dict[tuple[str, str], dict[str, Any]], reference: str = "BM5") -> None:
    """ΔSOC_imp against the reference design on the same cycle (in place)."""
    for (cyc, des), m in results.items():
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


def csv_rows(results) -> list[dict[str, Any]]:
    keys = ("cycle", "design", "dsoc_pct", "dsoc_imp_pct", "switches", "switches_per_s", "min_dt_s", "energy_kwh",
            "kwh_per_100km", "distance_km", "duration_s", "speed_rms_error_kmh", "sync_kwh", "syncs", "wall_s")
    return [{k: m.get(k) for k in keys} for (_, _), m in sorted(results.items())]
