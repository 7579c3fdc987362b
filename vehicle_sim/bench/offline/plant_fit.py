"""The plant's calibration fit: which parameters are free, within which bounds and why,
what they are fitted to, and the optimiser (``scripts/calibrate_plant.py`` runs it).

The fit sees four numbers of the thesis and nothing else: ΔSOC of 50:50 (BM5) and of
the optimal split (BM1, our oracle) on NEDC and FTP-75, appendix B (p. 97), with the
thesis's chapter-3 set-up (motor temperatures held at 60 °C, ideal clutch). Everything
else the thesis reports — the other cycles, the ordering of the 19 other designs, BM3
against BM4 — is held out and checked as validation (``validation.held_out``).

Four targets, four free parameters, one of each kind of load the cycles weigh
differently: the mass (acceleration: FTP-75 more than NEDC), the winding resistance
(copper loss ∝ M²: what separates one motor from two), the eddy-current coefficient
(iron loss ∝ ω²: NEDC's 120 km/h) and the inverter's standby power (∝ time: both).
The other loss coefficients keep the values of the first, hand-made calibration
(docs/plant.md says which). ``scipy.optimize.least_squares`` (trust-region reflective,
bounds, finite differences) on the relative residuals in %, from the generic starting
values of a control-oriented PMSM loss model: the fit is deterministic, so re-running
it reproduces its result.

Each residual evaluation is four full offline runs (NEDC and FTP-75, fifty and
oracle), spread over the machine's cores.
"""

from __future__ import annotations

import os
import re
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dbc.common.tomlfile import parse_toml
from vehicle_sim.bench.offline.simulate import policy_factory
from vehicle_sim.bench.offline.validation import THESIS_DSOC, THESIS_SETUP
from vehicle_sim.driving.cycles import get_cycle
from vehicle_sim.loop.runner import run_offline
from vehicle_sim.plant.parameters import DEFAULT_PARAMS, PlantParams, params_from_dict


@dataclass(frozen=True)
class Free:
    """One free parameter of the fit: ``section.key`` in the parameter file."""

    section: str
    key: str
    start: float       # the generic starting value the fit begins from
    lower: float
    upper: float
    decimals: int      # the fitted value is written rounded to this many decimals
    why: str           # the physical justification of the bounds

    @property
    def name(self) -> str:
        return f"{self.section}.{self.key}"


FREE = (
    Free("vehicle", "mass_kg", 1950.0, 1800.0, 2300.0, 0,
         "a compact-SUV body of ~1.5 t less its engine, plus a 40 kWh pack (~300 kg), a second motor, "
         "the prototype's measurement equipment and a driver"),
    Free("pmsm", "phase_resistance_ohm", 0.015, 0.010, 0.045, 4,
         "R_s of a 50 kW, 305 V PMSM with end windings and cables: 10-45 mΩ (k_c = 3R_s/k_t² = 0.06-0.26 W/(Nm)²)"),
    Free("pmsm", "eddy_loss_w_per_rad2_s2", 5.0e-4, 1.0e-4, 2.0e-3, 6,
         "iron eddy loss k_e: 0.1-2 kW at 10 000 rpm, the range of published 50 kW traction-motor loss splits"),
    Free("pmsm", "inverter_standby_w", 200.0, 30.0, 300.0, 0,
         "C₀: gate drives, DC-link discharge, control board and the share of the coolant pump: 30-300 W"),
)

# The targets, in the order of the residual vector.
TARGETS = tuple(sorted(THESIS_DSOC))
CYCLES = tuple(sorted({c for c, _ in TARGETS}))


def _sections(path: Path = DEFAULT_PARAMS) -> tuple[str, dict[str, Any]]:
    raw = path.read_bytes()
    return raw.decode("utf-8"), parse_toml(raw, str(path), ValueError)


def with_values(values: dict[str, float], path: Path = DEFAULT_PARAMS) -> PlantParams:
    """The parameter file at ``path`` with the free parameters set to ``values`` (by name)."""
    _, data = _sections(path)
    for name, v in values.items():
        section, key = name.split(".")
        data[section][key] = float(v)
    return params_from_dict(data, source=f"{path} (fit)")


def shipped_values(path: Path = DEFAULT_PARAMS) -> dict[str, float]:
    _, data = _sections(path)
    return {f.name: float(data[f.section][f.key]) for f in FREE}


def _run(args: tuple[dict[str, float], str, str, str]) -> tuple[str, str, float]:
    values, path, cycle, policy = args
    params = with_values(values, Path(path))
    r = run_offline(get_cycle(cycle), policy_factory(policy), params, THESIS_SETUP)
    return cycle, policy, float(r.metrics["dsoc_pct"])


def dsoc(values: dict[str, float], path: Path = DEFAULT_PARAMS, jobs: int | None = None,
         pool: ProcessPoolExecutor | None = None) -> dict[tuple[str, str], float]:
    """ΔSOC in % of each target run with the free parameters at ``values``."""
    work = [(values, str(path), c, p) for c, p in TARGETS]
    if pool is not None:
        out = list(pool.map(_run, work))
    elif (jobs or 1) <= 1:
        out = [_run(w) for w in work]
    else:
        with ProcessPoolExecutor(jobs) as ex:
            out = list(ex.map(_run, work))
    return {(c, p): v for c, p, v in out}


def residuals_pct(got: dict[tuple[str, str], float]) -> np.ndarray:
    """100 (ours / thesis − 1) per target, in the order of TARGETS."""
    return np.array([100.0 * (got[t] / THESIS_DSOC[t] - 1.0) for t in TARGETS])


def rounded(values: dict[str, float]) -> dict[str, float]:
    return {f.name: round(values[f.name], f.decimals) for f in FREE}


@dataclass
class FitResult:
    values: dict[str, float]              # the optimum, rounded as written to the file
    dsoc: dict[tuple[str, str], float]    # ΔSOC % of the targets at those values
    residuals_pct: np.ndarray
    evaluations: int
    status: str


def fit(path: Path = DEFAULT_PARAMS, jobs: int | None = None, log=print) -> FitResult:
    """Least squares from the starting values within the bounds (the parameters scaled to
    their bounds, so one step size fits them all)."""
    from scipy.optimize import least_squares

    lo = np.array([f.lower for f in FREE])
    span = np.array([f.upper - f.lower for f in FREE])
    jobs = jobs or os.cpu_count() or 1
    count = 0

    def unscale(z: np.ndarray) -> dict[str, float]:
        return {f.name: float(v) for f, v in zip(FREE, lo + span * z)}

    with ProcessPoolExecutor(jobs) as pool:
        def fun(z: np.ndarray) -> np.ndarray:
            nonlocal count
            count += 1
            r = residuals_pct(dsoc(unscale(z), path, pool=pool))
            log(f"  evaluation {count}: " + ", ".join(f"{f.key} {v:.6g}" for f, v in zip(FREE, lo + span * z))
                + " -> residuals % " + " ".join(f"{x:+.2f}" for x in r))
            return r

        z0 = (np.array([f.start for f in FREE]) - lo) / span
        # The step of the finite differences is 2 % of each range: the runs are deterministic,
        # but the oracle's switch decisions make ΔSOC step by ~1e-4 % at small changes.
        # It stops when the summed squares change by less than 0.1 % in a step (the residuals are
        # of the order of 1-5 %: well below what the model's shape leaves) or after 12 steps.
        res = least_squares(fun, z0, bounds=(0.0, 1.0), diff_step=0.02, xtol=1e-2, ftol=1e-3, max_nfev=12)
        values = rounded(unscale(res.x))
        got = dsoc(values, path, pool=pool)
    return FitResult(values, got, residuals_pct(got), count + 1, res.message)


def write_params(values: dict[str, float], out: Path, path: Path = DEFAULT_PARAMS) -> None:
    """The parameter file at ``path`` with the fitted values written in place of its own,
    every comment and every other value kept. Refuses to overwrite an existing ``out``."""
    text, _ = _sections(path)
    section = None
    lines = text.splitlines(keepends=True)
    todo = {f.name: f for f in FREE}
    for i, line in enumerate(lines):
        m = re.match(r"\s*\[(\w+)\]", line)
        if m:
            section = m.group(1)
            continue
        m = re.match(r"(\s*)(\w+)(\s*=\s*)([^#\n]*?)(\s*(#.*)?)$", line.rstrip("\n"))
        if m and f"{section}.{m.group(2)}" in todo:
            f = todo.pop(f"{section}.{m.group(2)}")
            v = values[f.name]
            lines[i] = f"{m.group(1)}{m.group(2)}{m.group(3)}{v!r}{m.group(5)}\n"
    if todo:
        raise ValueError(f"{path}: no line for {', '.join(todo)}")
    with open(out, "x", encoding="utf-8") as fh:
        fh.write("".join(lines))


def residual_table(got: dict[tuple[str, str], float]) -> str:
    """The fit's residuals as a Markdown table."""
    r = residuals_pct(got)
    rows = ["| cycle | split | thesis ΔSOC % | plant ΔSOC % | residual |", "|---|---|---|---|---|"]
    for (c, p), x in zip(TARGETS, r):
        label = "50:50 (BM5)" if p == "fifty" else "optimal (BM1, oracle)"
        rows.append(f"| {c} | {label} | {THESIS_DSOC[(c, p)]:.3f} | {got[(c, p)]:.3f} | {x:+.2f} % |")
    rows.append(f"\nRMS of the residuals {float(np.sqrt(np.mean(r * r))):.2f} %.")
    return "\n".join(rows)
