"""The thesis's results on the thesis set-up, and the controlled experiments that explain the rest.

The thesis set-up (``vehicle_sim.plant.model.thesis_options``) is the plant under the
assumptions the thesis states for its simulations. A controlled experiment is that set-up
with one physical effect switched back on (``VARIANTS``): what moves between the two is
that effect's, and nothing else's. ``run`` drives designs x cycles on any of them;
``metrics`` reduces a cycle's runs to the figures the thesis reports (ΔSOC_imp against
BM5, switches, BM13's switch reduction, |BM3 - BM4|, Kendall τ over appendix B).
docs/thesis_setup.md holds the tables it made, and the commands.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from concurrent.futures import ProcessPoolExecutor
from typing import Any

from vehicle_sim.bench.studies.designs import Job, run_job
from vehicle_sim.loop.metrics import improvement_pct
from vehicle_sim.plant.model import PlantOptions, thesis_options

# The controlled experiments: the thesis set-up, with one effect of the physical set-up at a time.
VARIANTS: dict[str, PlantOptions] = {
    "thesis": thesis_options(),
    "+ idle losses": thesis_options(idle_losses=True),         # eq. 3.4 off: a motor at zero torque pays its no-load losses
    "+ temperature": thesis_options(hold_temperatures_c=None),  # fig. 3.1's 60 °C off: the thermal plant from 25 °C
    "+ synchronisation": thesis_options(sync=True),            # §3.2's ideal clutch off: §3.3.3's ~500 ms synchronisation
    "+ current limit": thesis_options(current_limit=True),     # fig. 2.5 alone off: the inverter's I_max binds too
    "physical": PlantOptions(sync=False, hold_temperatures_c=60.0),  # the default study's set-up (opener study)
}
REFERENCE = "BM5"


def run(cycles: Iterable[str], designs: Iterable[str], options: PlantOptions, jobs: int | None = None,
        duration_s: float | None = None) -> dict[tuple[str, str], dict[str, Any]]:
    """Every design (and BM5, the reference) on every cycle: {(cycle, design): metrics}."""
    names = list(dict.fromkeys([*designs, REFERENCE]))
    work = [Job(c, d, options, duration_s=duration_s) for c in cycles for d in names]
    jobs = max(1, min(len(work), jobs or os.cpu_count() or 1))
    if jobs == 1:
        done = [run_job(j) for j in work]
    else:
        with ProcessPoolExecutor(jobs) as ex:
            done = list(ex.map(run_job, work))
    return {(j.cycle, j.design): m for j, m in done}


def dsoc_imp(results: dict[tuple[str, str], dict[str, Any]], cycle: str, design: str) -> float:
    """ΔSOC_imp of a design against BM5 on the same cycle and set-up, % (appendix B's metric)."""
    return improvement_pct(results[(cycle, design)]["dsoc_pct"], results[(cycle, REFERENCE)]["dsoc_pct"])


def switch_reduction_pct(results: dict[tuple[str, str], dict[str, Any]], cycle: str,
                         design: str = "BM13", base: str = "BM2") -> float:
    """How many fewer switches ``design`` makes than ``base``, % of base's (tables 3.3/3.4)."""
    b = results[(cycle, base)]["switches"]
    return 100.0 * (b - results[(cycle, design)]["switches"]) / b if b else 0.0


def kendall_tau(ours: list[float], theirs: list[float]) -> float:
    """Kendall's τ-b (ties counted fairly: three designs never switch)."""
    from scipy.stats import kendalltau  # deferred: scipy takes a second to import

    return float(kendalltau(ours, theirs).statistic)
