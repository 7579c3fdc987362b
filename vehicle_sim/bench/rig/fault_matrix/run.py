"""Running one scenario of the fault matrix: the rig with the scenario's faults injected.

``run_scenario`` runs the rig (embedded, or two processes on a shared bus) and
hands its log to ``judge``; ``baseline_run`` makes the attack-free run of the
same cycle that an attack's rear torque is held against. Its own module: this
is the part that starts a rig and takes its time (seconds a scenario), apart
from what reads the log afterwards.
"""

from __future__ import annotations

import tempfile
import threading
import time
import traceback
from pathlib import Path

from vehicle_sim.bench.rig import session
from vehicle_sim.bench.rig.config import RigConfig, RigError
from vehicle_sim.bench.rig.fault_matrix.judge import Outcome, analyse, judge
from vehicle_sim.bench.rig.fault_matrix.scenarios import Scenario


def run_scenario(sc: Scenario, bus: dict | None = None, workdir: str | Path | None = None,
                 ack_timeout: float = 2.0, dbc: str | Path | None = None, baseline: str | Path | None = None) -> Outcome:
    """Run one scenario (embedded unless ``bus`` names one shared by two processes), on ``dbc``
    (None: dbc/opener.dbc). An attack's rear torque is held against ``baseline``, a log of the
    same cycle without faults; without one, an attack-free embedded run is made once (``baseline_run``)."""
    if sc.processes and bus is None:
        raise ValueError(f"{sc.name}: needs two processes on a shared bus")
    workdir = Path(workdir or tempfile.mkdtemp(prefix="opener-faults-"))
    slug = "".join(c if c.isalnum() else "_" for c in sc.name).strip("_")
    log = workdir / f"{slug}.mcap"
    fault_args = [a for f in sc.faults for a in ("--fault", f)]
    cfg = RigConfig(["--cycle", sc.cycle, "--duration", str(sc.duration_s)], [], [], sc.strategy, sc.mode,
                        bus, log, ack_timeout, quiet=True, fault_args=fault_args,
                        dbc=Path(dbc) if dbc is not None else None)
    out = Outcome(sc, log=str(log), two_process=bus is not None, dbc=str(dbc) if dbc is not None else None)
    if sc.expect.torque_kept_nm is not None:
        try:
            out.baseline_log = str(baseline if baseline is not None else baseline_run(sc, workdir, dbc, ack_timeout))
        except RigError as exc:  # judged below: no tick to compare
            out.report["baseline_error"] = str(exc)
    t0 = time.monotonic()
    try:
        rep = session.run(cfg, threading.Event(), log=lambda s: None)
        out.completed = not rep.get("stopped_early")
        out.report = rep
    except RigError as exc:
        out.stop_reason = str(exc)
    except Exception as exc:  # noqa: BLE001 - an unhandled exception is what the matrix looks for
        out.stop_reason = f"UNHANDLED {type(exc).__name__}: {exc}"
        out.report["traceback"] = traceback.format_exc()
    out.wall_s = time.monotonic() - t0
    if log.exists():
        analyse(out, log)
    judge(out)
    return out


_BASELINES: dict[tuple, Path] = {}


def baseline_run(sc: Scenario, workdir: Path, dbc: str | Path | None = None, ack_timeout: float = 2.0) -> Path:
    """The log of an attack-free embedded run of ``sc``'s cycle (made once per cycle, duration,
    strategy, mode and matrix in this process). Embedded for every topology: in lock-step the
    plant's torque per tick depends on the frames, not on the transport that carried them."""
    key = (sc.cycle, sc.duration_s, sc.strategy, sc.mode, str(dbc))
    got = _BASELINES.get(key)
    if got is not None and got.exists():
        return got
    log = Path(workdir) / f"baseline_{sc.cycle}_{sc.duration_s:g}s_{sc.strategy}_{sc.mode}.mcap"
    cfg = RigConfig(["--cycle", sc.cycle, "--duration", str(sc.duration_s)], [], [], sc.strategy, sc.mode, None, log,
                    ack_timeout, quiet=True, dbc=Path(dbc) if dbc is not None else None, overwrite=True)
    session.run(cfg, threading.Event(), log=lambda s: None)
    _BASELINES[key] = log
    return log

