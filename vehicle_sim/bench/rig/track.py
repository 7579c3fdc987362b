"""Test-track runs of chapter 5: one course, one strategy, several seeded drivers.

Each run is a lock-step drive of the course through the rig - the ECU and the
plant as two processes on the bus (vcan0, or the bus named), or all three in
one process on python-can's virtual bus where there is none - with the front
clutch's synchronisation on (the thesis: "clutch control with synchronization
... was active during all test runs"), recorded to its own MCAP log. Run i
gets the driver seed ``seed + i``: the same seed gives the same drivers for
every strategy (a paired comparison); different seeds, different drivers (as
on a real proving ground).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from vehicle_sim.bench.rig import session
from vehicle_sim.bench.rig.config import RigConfig, log_dir, run_stamp


def track_log_dir() -> Path:
    """Where the test-track logs go unless told: track/ in the logs' folder (config.log_dir)."""
    return log_dir() / "track"


@dataclass(frozen=True)
class TrackRequest:
    course_args: list[str]        # --course N | --course-file F
    course_name: str
    strategy: str
    runs: int
    seed: int
    bus: dict | None              # None: embedded
    log_dir: Path
    cal_args: list[str]
    plant_args: list[str]         # must contain --sync
    ack_timeout: float = 2.0
    dbc: Path | None = None


def log_path(req: TrackRequest, run: int, stamp: str) -> Path:
    return req.log_dir / f"{stamp}_{req.course_name}_{req.strategy}_run{run}_seed{req.seed + run - 1}.mcap"


def run_track(req: TrackRequest, stop: threading.Event, say: Callable[[str], None] = print,
              on_progress: Callable[[float], None] | None = None) -> list[dict]:
    """Drive the runs one after the other; a report per run (with its log's path).
    ``on_progress(t_sim_s)``: the simulated seconds of all runs so far."""
    stamp = run_stamp()
    reports = []
    driven_s = 0.0
    for i in range(1, req.runs + 1):
        if stop.is_set():
            break
        seed = req.seed + i - 1
        cfg = RigConfig(req.course_args + ["--driver-seed", str(seed)], req.plant_args, req.cal_args,
                            req.strategy, "lockstep", req.bus, log_path(req, i, stamp), req.ack_timeout, dbc=req.dbc,
                            metadata={"course": req.course_name, "run": i, "runs": req.runs, "driver_seed": seed})
        before = driven_s
        rep = session.run(cfg, stop, on_progress=None if on_progress is None else (lambda t: on_progress(before + t)))
        driven_s += rep.get("duration_s") or 0.0
        rep["run"], rep["driver_seed"] = i, seed
        reports.append(rep)
        say(f"  run {i}/{req.runs} (driver seed {seed}): {rep['duration_s']:.1f} s, {rep['energy_kwh']:.4f} kWh, "
            f"{rep['switches']} switches" + ("" if rep.get("course_completed", True) else ", END NOT REACHED")
            + f" -> {rep['log']}")
        if rep.get("recording_error") or rep.get("stopped_early"):
            break
    return reports
