"""`opener simulate`: one offline run, its report and its reference."""

from __future__ import annotations

import csv
import os
import pickle
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from firmware_py.core.calibration import load_calibration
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
    m["setup"] = options.setup
    m["sync"] = options.sync
    m["hold_temperatures_c"] = options.hold_temperatures_c
    return SimulateOutcome(res, ref, m)


def reference_metrics(cycle, params: PlantParams, options: PlantOptions, ecu_path, map_path) -> dict[str, Any]:
    """BM5 (the ECU's 50:50 design) offline on ``cycle``: the ΔSOC_imp reference of a rig run."""
    res = run_offline(cycle, ecu_factory(load_calibration(ecu_path, map_path), "BM5"), params, options)
    return {"dsoc_pct": res.metrics["dsoc_pct"], "wall_s": res.wall_s}


# The reference's process, up to the moment it may import the bench: dead with the command
# (PR_SET_PDEATHSIG: a command killed with SIGKILL cannot end it, and it would drive a whole cycle
# on for nobody), set before the seconds of imports, and gone at once where the command died
# before it was set (its parent is then no longer the command); below the rig in the scheduler's
# eyes (it must not take the CPU from a real-time run); deaf to Ctrl-C (the rig stops, then this
# is dropped).
_CHILD = """\
import ctypes, os, signal, sys
signal.signal(signal.SIGINT, signal.SIG_IGN)
if sys.platform.startswith("linux"):
    ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != {parent}:
        os._exit(0)
os.nice(19)
from vehicle_sim.bench.offline.simulate import _reference_main
_reference_main()
"""


def _reference_main() -> None:
    """The reference process: its arguments pickled on stdin, its metrics (or its error, one line)
    pickled on stdout."""
    args = pickle.loads(sys.stdin.buffer.read())
    try:
        got: dict[str, Any] | str = reference_metrics(*args)
    except Exception as exc:  # noqa: BLE001 - said to the command, which reports the run without ΔSOC_imp
        got = f"{type(exc).__name__}: {exc}".splitlines()[0]
    sys.stdout.buffer.write(pickle.dumps(got))
    sys.stdout.buffer.flush()


class BackgroundReference:
    """The BM5 reference of ``opener run``, driven offline in a process of its own while the rig
    runs (the rig's own CPU stays the rig's: niced; a fresh interpreter, not a fork of a process
    with threads).

    A plain child process with pipes, not a multiprocessing pool: a pool's queues are POSIX
    semaphores, which need /dev/shm - without it the command ended in a traceback - and it
    starts a resource tracker process beside the worker. ``skipped``: why there is no reference
    (it could not be started), one line, else None; the rig runs either way."""

    def __init__(self, cycle, params: PlantParams, options: PlantOptions, ecu_path=None, map_path=None) -> None:
        self.skipped: str | None = None
        self._out: tuple[bytes, bytes] | None = None
        self._error: str | None = None
        self._proc: subprocess.Popen | None = None
        self._thread: threading.Thread | None = None
        try:
            payload = pickle.dumps((cycle, params, options, None if ecu_path is None else str(ecu_path),
                                    None if map_path is None else str(map_path)))
            # Its own session: the terminal's Ctrl-C goes to the rig alone. Its stdio are pipes of
            # its own: a reader waiting for the end of the command's (a pipe) does not wait for it.
            self._proc = subprocess.Popen([sys.executable, "-c", _CHILD.format(parent=os.getpid())],
                                          stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                          start_new_session=True)
        except (OSError, pickle.PicklingError) as exc:
            self.skipped = f"BM5 reference skipped: cannot start its process ({getattr(exc, 'strerror', None) or exc})"
            return
        # The arguments (a cycle's arrays) may fill the pipe before the child reads them: written,
        # and the answer read, off the command's thread.
        self._thread = threading.Thread(target=self._talk, args=(payload,), name="bm5-reference", daemon=True)
        self._thread.start()

    def _talk(self, payload: bytes) -> None:
        assert self._proc is not None  # started before this thread
        try:
            self._out = self._proc.communicate(payload)
        except (OSError, ValueError) as exc:  # the process was ended under it (cancel)
            self._error = str(exc)

    def result(self) -> dict[str, Any] | str:
        """The reference's metrics (with ``waited_s``: how long the command waited for it after
        the rig), or why there are none (one line)."""
        if self.skipped:
            return self.skipped
        assert self._thread is not None and self._proc is not None  # both made where nothing was skipped
        t = time.perf_counter()
        self._thread.join()
        waited = time.perf_counter() - t
        out, err = self._out or (b"", b"")
        try:
            got = pickle.loads(out) if out else None
        except Exception:  # noqa: BLE001 - a truncated answer: the process died mid-write
            got = None
        if isinstance(got, dict):
            return {**got, "waited_s": waited}
        if isinstance(got, str):
            return f"the reference run failed: {got}"
        last = next((ln for ln in reversed(err.decode(errors="replace").splitlines()) if ln.strip()), None)
        why = last or self._error or f"its process ended with status {self._proc.returncode}"
        return f"the reference run failed: {why}"

    def cancel(self) -> None:
        """A run stopped early (its reference would cover the whole cycle) or failed: drop it."""
        # Ended, not waited for: a niced interpreter's own teardown on a busy machine took seconds.
        if self._proc is not None and self._proc.poll() is None:
            self._proc.kill()
        if self._thread is not None:
            self._thread.join(timeout=10)
