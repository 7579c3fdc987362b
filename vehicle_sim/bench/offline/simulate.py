"""`opener simulate`: one offline run, its report and its reference."""

from __future__ import annotations

import csv
import ctypes
import multiprocessing
import os
import signal
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from firmware_py.calibration import load_calibration
from vehicle_sim.bench.offline.ecu_adapter import ecu_factory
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

THESIS_DIR = Path(__file__).resolve().parents[2] / "data" / "thesis"


def thesis_values(cycle: str, design: str, sync: bool) -> dict[str, Any] | None:
    """The thesis's own result for this cycle and design where it gives one, for a report to
    set beside ours: with synchronisation modelled its §3.3.3 tables where they hold the design
    (appendix_b_predictive.csv), else appendix B (the ideal clutch of §3.2). ``source`` says which."""
    tables = [("appendix_b_predictive.csv", "§3.3.3, synchronisation modelled")] if sync else []
    tables.append(("appendix_b.csv", "appendix B, ideal clutch"))
    for name, source in tables:
        with open(THESIS_DIR / name, newline="", encoding="utf-8") as fh:
            for r in csv.DictReader(fh):
                if r["cycle"] == cycle and r["design"] == design:
                    vals = {k: float(r[k]) if r[k] else None for k in ("dsoc_pct", "dsoc_imp_pct", "switches", "min_dt_s")}
                    return {**vals, "source": source, "thesis_cycle": r["thesis_cycle"]}
    return None


def policy_factory(name: str):
    cls = POLICIES[name]
    return lambda plant: ReferenceController(plant, cls(plant))


def add_thesis(m: dict[str, Any], cycle: str, design: str, sync: bool, whole: bool) -> None:
    """``m["thesis"]``: the thesis's value for a whole cycle it ran with this design (none for a
    part of one: its values are the whole cycle's)."""
    th = thesis_values(cycle, "BM5" if design == "fifty" else design, sync)
    if th is not None and whole:
        m["thesis"] = th


@dataclass
class SimulateOutcome:
    result: RunResult
    reference: RunResult | None
    report: dict[str, Any]


def simulate(cycle: Cycle, params: PlantParams, options: PlantOptions, make_controller, label: str,
             label_key: str = "policy", reference: bool = True, make_reference=None,
             driver=None, on_progress=None, on_reference_progress=None) -> SimulateOutcome:
    """Run ``cycle`` with the controller, and BM5 (50:50) on the same set-up as reference
    (``make_reference``; the bench's fifty policy unless given). ``on_progress(t_sim_s)`` /
    ``on_reference_progress(t_sim_s)``: as the run / the reference run goes (runner.run_offline)."""
    t0 = time.perf_counter()
    res = run_offline(cycle, make_controller, params, options, driver=driver, on_progress=on_progress)
    ref = None
    m = dict(res.metrics)
    if reference:
        if label in ("fifty", "BM5"):
            m["dsoc_imp_pct"] = 0.0
        else:
            ref = run_offline(cycle, make_reference or policy_factory("fifty"), params, options, driver=driver,
                              on_progress=on_reference_progress)
            m["dsoc_imp_pct"] = improvement_pct(m["dsoc_pct"], ref.metrics["dsoc_pct"])
            m["reference_dsoc_pct"] = ref.metrics["dsoc_pct"]
            m["reference_wall_s"] = ref.wall_s
        m["reference"] = "BM5"
    m[label_key] = label
    m["wall_s"] = res.wall_s   # the run's own loop (what real_time_factor refers to)
    m["wall_total_s"] = time.perf_counter() - t0  # run + reference + the reports' reductions
    m["real_time_factor"] = m["duration_s"] / res.wall_s if res.wall_s > 0 else None
    m["plant"] = f"{params.meta.name} {params.meta.version}"
    m["sync"] = options.sync
    m["hold_temperatures_c"] = options.hold_temperatures_c
    return SimulateOutcome(res, ref, m)


def _background_child() -> None:
    # Below the rig in the scheduler's eyes (it must not take the CPU from a real-time run),
    # and deaf to the terminal's Ctrl-C: the rig stops, then this is dropped.
    os.nice(19)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if sys.platform.startswith("linux"):
        # Dead with its parent (PR_SET_PDEATHSIG): a command killed with SIGKILL cannot end it,
        # and it would drive a whole cycle on for nobody.
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL, 0, 0, 0)
        if os.getppid() == 1:  # the parent died before the line above
            os._exit(0)
    # Nor does it hold the command's stdout and stderr: a reader waiting for their end (a pipe)
    # would wait for the reference. It says nothing; its result and its errors come back by the pool.
    null = os.open(os.devnull, os.O_RDWR)
    for fd in (0, 1, 2):
        os.dup2(null, fd)
    os.close(null)


def reference_metrics(cycle, params: PlantParams, options: PlantOptions, ecu_path, map_path) -> dict[str, Any]:
    """BM5 (the ECU's 50:50 design) offline on ``cycle``: the ΔSOC_imp reference of a rig run."""
    res = run_offline(cycle, ecu_factory(load_calibration(ecu_path, map_path), "BM5"), params, options)
    return {"dsoc_pct": res.metrics["dsoc_pct"], "wall_s": res.wall_s}


class BackgroundReference:
    """The BM5 reference of ``opener run``, driven offline in a process of its own while the rig
    runs (the rig's own CPU stays the rig's: niced; a fresh interpreter, not a fork of a process
    with threads)."""

    def __init__(self, cycle, params: PlantParams, options: PlantOptions, ecu_path=None, map_path=None) -> None:
        self._pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"),
                                         initializer=_background_child)
        self._future = self._pool.submit(reference_metrics, cycle, params, options,
                                         None if ecu_path is None else str(ecu_path),
                                         None if map_path is None else str(map_path))

    def result(self) -> dict[str, Any] | str:
        """The reference's metrics (with ``waited_s``: how long the command waited for it after
        the rig), or why there are none (one line)."""
        t = time.perf_counter()
        try:
            got = self._future.result()
        except Exception as exc:  # noqa: BLE001 - a reference that failed leaves the run's report without ΔSOC_imp
            return f"the reference run failed: {type(exc).__name__}: {exc}".splitlines()[0]
        finally:
            waited = time.perf_counter() - t
            self._end()
        return {**got, "waited_s": waited}

    def cancel(self) -> None:
        """A run stopped early (its reference would cover the whole cycle) or failed: drop it."""
        self._future.cancel()
        self._end()

    def _end(self) -> None:
        # Ended, not waited for: a niced interpreter's own teardown on a busy machine took seconds.
        for p in list((getattr(self._pool, "_processes", None) or {}).values()):
            p.terminate()
        self._pool.shutdown(wait=True, cancel_futures=True)
