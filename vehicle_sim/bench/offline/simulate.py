"""`opener simulate`: one offline run, its report and its reference."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from vehicle_sim.bench.offline.policies import POLICIES
from vehicle_sim.driving.cycles import Cycle
from vehicle_sim.loop.metrics import improvement_pct
from vehicle_sim.loop.reference_controller import ReferenceController
from vehicle_sim.loop.report import format_report  # noqa: F401  (opener simulate's report)
from vehicle_sim.loop.runner import RunResult, run_offline
from vehicle_sim.plant.model import PlantOptions
from vehicle_sim.plant.parameters import PlantParams

JSON_KEYS = (
    "cycle", "policy", "strategy", "duration_s", "distance_km", "dsoc_pct", "dsoc_imp_pct", "energy_kwh",
    "kwh_per_100km", "switches", "switches_per_s", "min_dt_s", "speed_rms_error_kmh",
    "speed_max_error_kmh", "friction_brake_kwh", "recuperated_wheel_kwh", "sync_kwh", "syncs",
    "energy_balance_residual_pct", "wall_s",
)


def policy_factory(name: str):
    cls = POLICIES[name]
    return lambda plant: ReferenceController(plant, cls(plant))


@dataclass
class SimulateOutcome:
    result: RunResult
    reference: RunResult | None
    report: dict[str, Any]


def simulate(cycle: Cycle, params: PlantParams, options: PlantOptions, make_controller, label: str,
             label_key: str = "policy", reference: bool = True, make_reference=None,
             driver=None) -> SimulateOutcome:
    """Run ``cycle`` with the controller, and BM5 (50:50) on the same set-up as reference
    (``make_reference``; the bench's fifty policy unless given)."""
    res = run_offline(cycle, make_controller, params, options, driver=driver)
    ref = None
    m = dict(res.metrics)
    if reference:
        if label in ("fifty", "BM5"):
            m["dsoc_imp_pct"] = 0.0
        else:
            ref = run_offline(cycle, make_reference or policy_factory("fifty"), params, options, driver=driver)
            m["dsoc_imp_pct"] = improvement_pct(m["dsoc_pct"], ref.metrics["dsoc_pct"])
            m["reference_dsoc_pct"] = ref.metrics["dsoc_pct"]
    m[label_key] = label
    m["wall_s"] = res.wall_s
    m["real_time_factor"] = m["duration_s"] / res.wall_s if res.wall_s > 0 else None
    m["plant"] = f"{params.meta.name} {params.meta.version}"
    m["sync"] = options.sync
    m["hold_temperatures_c"] = options.hold_temperatures_c
    return SimulateOutcome(res, ref, m)
