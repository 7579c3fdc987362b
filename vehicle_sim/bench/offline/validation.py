"""Validation of the plant against the thesis (appendix B) and its own energy account.

The thesis's chapter-3 benchmarks ran with the motor temperatures held at
60 °C and without the clutch synchronisation model (that only came in §3.3.3),
so the comparison uses the same set-up: ``THESIS_SETUP``.
"""

from __future__ import annotations

import csv
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any

from vehicle_sim.bench.offline.simulate import policy_factory
from vehicle_sim.driving.cycles import BUILTIN, get_cycle
from vehicle_sim.loop.metrics import improvement_pct
from vehicle_sim.loop.runner import run_offline
from vehicle_sim.plant.model import PlantOptions
from vehicle_sim.plant.parameters import load_params

# The physical plant in the thesis's chapter-3 conditions (60 °C, ideal clutch): what the fit and
# these bounds use. Not ``--setup thesis`` (vehicle_sim.plant.model.thesis_options), which also
# charges no idle losses (eq. 3.4): docs/thesis_setup.md, tests/validation/.
THESIS_SETUP = PlantOptions(sync=False, hold_temperatures_c=60.0)

# Appendix B, basic designs: ΔSOC in % (BM5 = 50:50, BM1 = optimal).
THESIS_DSOC = {
    ("nedc", "fifty"): 4.221598828,
    ("nedc", "oracle"): 3.939598894,
    ("ftp75", "fifty"): 7.345751228,
    ("ftp75", "oracle"): 7.019788576,
}
THESIS_IMPROVEMENT = {  # BM1 vs BM5, %
    "nedc": 6.68, "ftp75": 4.44, "artemis-urban": 4.58, "artemis-rural": 4.45, "artemis-motorway130": 5.29,
}
DSOC_TOLERANCE = 0.10          # ±10 % of the thesis's value
IMPROVEMENT_RANGE = (3.0, 9.0)  # % on every shipped cycle
BALANCE_TOLERANCE_PCT = 0.5


@dataclass
class CycleValidation:
    cycle: str
    metrics: dict[str, dict[str, Any]]  # policy -> metrics

    @property
    def improvement_pct(self) -> float:
        return improvement_pct(self.metrics["oracle"]["dsoc_pct"], self.metrics["fifty"]["dsoc_pct"])


def _run_cycle(args: tuple[str, str | None, PlantOptions]) -> CycleValidation:
    name, params_path, options = args
    params = load_params(params_path)
    cyc = get_cycle(name)
    out = {}
    for policy in ("fifty", "oracle"):
        r = run_offline(cyc, policy_factory(policy), params, options)
        m = dict(r.metrics)
        m["wall_s"] = r.wall_s
        out[policy] = m
    return CycleValidation(name, out)


def validate_cycles(params_path: str | None = None, cycles=BUILTIN, options: PlantOptions = THESIS_SETUP,
                    jobs: int | None = None) -> list[CycleValidation]:
    """Run fifty and oracle on every cycle (in parallel over the machine's cores)."""
    jobs = jobs or min(len(cycles), os.cpu_count() or 1)
    work = [(c, params_path, options) for c in cycles]
    if jobs <= 1:
        return [_run_cycle(w) for w in work]
    with ProcessPoolExecutor(jobs) as ex:
        return list(ex.map(_run_cycle, work))


def check(results: list[CycleValidation], improvement: bool = True) -> list[str]:
    """Every bound of the plant validation (docs/plant.md) that does not hold, as a sentence (empty = all hold).

    ``improvement=False`` leaves out the oracle's 3-9 % range: for the physical set-up
    (synchronisation on), where the greedy oracle is blind to what a switch costs and the
    thesis has no such design, that figure is a comparison, not a bound."""
    bad = []
    by = {r.cycle: r for r in results}
    for (cyc, pol), ref in THESIS_DSOC.items():
        if cyc in by:
            got = by[cyc].metrics[pol]["dsoc_pct"]
            if abs(got / ref - 1) > DSOC_TOLERANCE:
                bad.append(f"{cyc}/{pol}: ΔSOC {got:.3f} % is more than ±10 % from the thesis's {ref:.3f} %")
    for r in results:
        imp = r.improvement_pct
        if improvement and not (IMPROVEMENT_RANGE[0] <= imp <= IMPROVEMENT_RANGE[1]):
            bad.append(f"{r.cycle}: oracle improvement {imp:.2f} % outside {IMPROVEMENT_RANGE}")
        for pol, m in r.metrics.items():
            for key in ("energy_balance_residual_pct", "energy_balance_soc_residual_pct"):
                if abs(m[key]) > BALANCE_TOLERANCE_PCT:
                    bad.append(f"{r.cycle}/{pol}: energy balance ({key}) off by {m[key]:.3f} %")
            if m["speed_rms_error_kmh"] > 1.0:
                bad.append(f"{r.cycle}/{pol}: speed RMS error {m['speed_rms_error_kmh']:.2f} km/h > 1 km/h")
    return bad


def format_tables(results: list[CycleValidation]) -> str:
    lines = []
    lines.append("ΔSOC against the thesis (appendix B; set-up: temperatures held at 60 °C, ideal clutch)")
    lines.append(f"  {'cycle':8s} {'split':22s} {'thesis %':>9s} {'plant %':>9s} {'diff':>7s}")
    by = {r.cycle: r for r in results}
    for (cyc, pol), ref in THESIS_DSOC.items():
        if cyc not in by:
            continue
        got = by[cyc].metrics[pol]["dsoc_pct"]
        label = "50:50 (BM5)" if pol == "fifty" else "optimal (BM1/oracle)"
        lines.append(f"  {cyc:8s} {label:22s} {ref:9.3f} {got:9.3f} {100 * (got / ref - 1):+6.1f}%")
    lines.append("")
    lines.append("Improvement of the optimal split over 50:50 (thesis: 4.4-6.7 % on its five cycles)")
    lines.append(f"  {'cycle':20s} {'thesis %':>9s} {'plant %':>8s} {'#sw':>5s} {'kWh/100km':>10s} {'RMS km/h':>9s} {'max km/h':>9s}")
    for r in results:
        th = THESIS_IMPROVEMENT.get(r.cycle)
        f = r.metrics["fifty"]
        lines.append(
            f"  {r.cycle:20s} {(f'{th:.2f}') if th else '-':>9s} {r.improvement_pct:8.2f} {r.metrics['oracle']['switches']:5d} "
            f"{f['kwh_per_100km']:10.1f} {f['speed_rms_error_kmh']:9.2f} {max(f['speed_max_error_kmh'], r.metrics['oracle']['speed_max_error_kmh']):9.2f}")
    lines.append("")
    lines.append("Energy balance: battery = traction + all losses + friction braking - recuperation, i.e.")
    lines.append("battery energy = road loads + friction brakes + losses (motors, inverters, gears, battery, spin-down) + ΔKE;")
    lines.append("battery side once from ∫OCV·I dt (residual) and once from ΔSOC as ∫OCV dQ (residual from SOC)")
    lines.append(f"  {'cycle':20s} {'split':6s} {'battery kWh':>11s} {'traction':>9s} {'recup':>7s} {'friction':>8s} {'losses':>7s} {'residual %':>11s} {'from SOC %':>11s}")
    for r in results:
        for pol, m in r.metrics.items():
            losses = m["motor_losses_kwh"] + m["gear_losses_kwh"] + m["battery_losses_kwh"]
            lines.append(
                f"  {r.cycle:20s} {pol:6s} {m['battery_chemical_kwh']:11.4f} {m['traction_wheel_kwh']:9.4f} "
                f"{m['recuperated_wheel_kwh']:7.4f} {m['friction_brake_kwh']:8.4f} {losses:7.4f} {m['energy_balance_residual_pct']:11.2e} {m['energy_balance_soc_residual_pct']:11.2e}")
    return "\n".join(lines)


# -- held out: what the calibration fit (plant_fit) never saw ------------------------------

def read_study(path) -> list[dict[str, Any]]:
    """The rows of an ``opener study`` results.csv (ours beside the thesis's appendix B)."""

    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def orderings(rows: list[dict[str, Any]], reference: str = "BM5") -> dict[str, dict[str, float]]:
    """Kendall's τ-b, per cycle, between the thesis's and our ordering of the designs other
    than the reference, by ΔSOC_imp and by number of switches (scipy.stats.kendalltau:
    τ-b counts tied designs, such as the three that never switch, fairly)."""
    from scipy.stats import kendalltau

    out: dict[str, dict[str, float]] = {}
    for cyc in sorted({r["cycle"] for r in rows}):
        rr = [r for r in rows if r["cycle"] == cyc and r["design"] != reference and r["thesis_dsoc_imp_pct"]]
        out[cyc] = {
            key: float(kendalltau([float(r[key]) for r in rr], [float(r[f"thesis_{key}"]) for r in rr]).statistic)
            for key in ("dsoc_imp_pct", "switches")
        }
        out[cyc]["designs"] = len(rr)
    return out


def single_motor(rows: list[dict[str, Any]]) -> dict[str, dict[str, tuple[float, float]]]:
    """ΔSOC_imp (ours, thesis's) of front only (BM3) and rear only (BM4) per cycle:
    with BM5 (= 0 by definition) the relative positions the thesis reports as BM3 ≈ BM4."""
    out: dict[str, dict[str, tuple[float, float]]] = {}
    for r in rows:
        if r["design"] in ("BM3", "BM4"):
            out.setdefault(r["cycle"], {})[r["design"]] = (float(r["dsoc_imp_pct"]), float(r["thesis_dsoc_imp_pct"]))
    return out


HELD_OUT_CYCLES = tuple(c for c in THESIS_IMPROVEMENT if c not in {cyc for cyc, _ in THESIS_DSOC})
