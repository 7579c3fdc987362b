"""The options and resolvers several ``opener`` commands share: the ECU calibration, the
strategy's name, the executor of the studies, the rig's bus, what the rig passes on to
its two processes, and the studies' list and grid values.

The plant's own options (what is driven, the plant's set-up) are in
``vehicle_sim.options``, below the commands: the plant process uses them too.
"""

from __future__ import annotations

import argparse
import math
import signal
import threading
from collections.abc import Callable
from pathlib import Path
from types import FrameType
from typing import Any, Literal

from dbc.bus.opening import default_bus_available
from dbc.bus.options import VIRTUAL_REACH, configured, describe, given, is_virtual, resolve
from dbc.common.cli import number_list, positive_int
from dbc.common.errors import EXIT_INTERRUPTED, UsageError
from firmware_py.core.calibration import load_calibration
from vehicle_sim.bench.offline.executors import make_executor
from vehicle_sim.bench.studies.designs import with_design


# -- ending a long command by a signal ---------------------------------------------------
class SignalStop:
    """SIGINT and SIGTERM set ``event``: the command ends its run cleanly, writing what it has.

    A context manager; the handlers it replaced are back on exit (the test suite runs
    commands in-process). Exit status after Ctrl-C is 130 (the job was interrupted: its
    report covers the part done); after SIGTERM, a supervisor's request to stop, the
    command's own status (0 when it stopped cleanly), with ``stopped_early`` in its report."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.signum: int | None = None
        self._saved: dict[int, Callable[[int, FrameType | None], Any] | int | None] = {}   # signal.signal's

    def _on(self, signum, frame) -> None:
        if self.signum is None:
            self.signum = signum
        self.event.set()

    def __enter__(self) -> SignalStop:
        for s in (signal.SIGINT, signal.SIGTERM):
            self._saved[s] = signal.signal(s, self._on)
        return self

    def __exit__(self, *exc) -> Literal[False]:
        for s, h in self._saved.items():
            signal.signal(s, h)
        return False

    def status(self, otherwise: int) -> int:
        """The exit status: 130 after Ctrl-C, else ``otherwise``."""
        return EXIT_INTERRUPTED if self.signum == signal.SIGINT else otherwise


def refuse_existing_log(path: Path | None, overwrite: bool) -> None:
    """A log is never overwritten by accident: an existing --log file needs --overwrite.
    (A device or a pipe - /dev/null, a FIFO - is no file to lose: it is written to.)"""
    if path is not None and not overwrite and path.is_file():
        raise UsageError(f"{path} exists: refusing to overwrite a log (choose another file, or add --overwrite)")


# -- the ECU calibration and the strategy --------------------------------------------
def add_calibration_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--ecu-calibration", metavar="FILE", type=Path, default=None,
                   help="ECU calibration (default firmware_py/cal/ecu.toml)")
    p.add_argument("--motor-map", metavar="FILE", type=Path, default=None,
                   help="generated split tables (default firmware_py/cal/motor_map.npz)")
    p.add_argument("--predictor", metavar="FILE", type=Path, default=None,
                   help="switch-predictor weights for the predictive designs (default firmware_py/cal/predictor.npz; "
                        "opener train-predictor makes them)")


def resolve_calibration(args: argparse.Namespace):
    cal = load_calibration(args.ecu_calibration, args.motor_map, getattr(args, "predictor", None))
    if getattr(args, "strategy", None):
        cal.design(args.strategy)  # unknown strategy: one-line error now, not mid-run
    return cal


def strategy_name(cal, name: str) -> str:
    return with_design(cal, name.upper()).design(name).name


# -- the executor of the studies -----------------------------------------------------
MAX_JOBS = 256  # parallel workers: more CPUs than one machine has today; a study has ~100 runs to share out
GRID_NM = (0.0, 1000.0)   # α/β hysteresis half-widths: the motors' peak torque is 210 Nm each
MAX_GRID_POINTS = 50      # per axis: a 50 x 50 heat map is 2500 runs a cycle (the thesis's is 9 x 9)


def jobs_type():
    """An argparse ``type`` for --jobs."""
    return positive_int(MAX_JOBS)


def add_executor_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--executor", choices=["local", "dask"], default="local",
                   help="local worker processes (default) or a Dask cluster")
    p.add_argument("--scheduler", metavar="ADDR",
                   help="with --executor dask: an existing scheduler (tcp://host:8786); without, a LocalCluster")


def executor_from_args(args: argparse.Namespace):
    """The executor of --executor/--scheduler/--jobs."""
    if args.jobs is not None and args.jobs < 1:
        raise UsageError(f"--jobs must be >= 1, got {args.jobs}")
    if args.scheduler and args.executor != "dask":
        raise UsageError("--scheduler needs --executor dask")
    return make_executor(args.executor, args.jobs, args.scheduler)


# -- the rig: its bus and what it passes on to the two processes ----------------------
def choose_bus(args) -> tuple[dict | None, str]:
    """The rig's bus: the one named (python-can's options or config), else vcan0 where it
    exists, else None - the ECU, the plant and the recorder in this process on python-can's
    virtual bus (the same lock-step protocol). A virtual bus named (-i virtual, or in
    python-can's config) is that bus, in this process: it reaches no other. Also a line saying which."""
    virtual_given = given(args).get("interface") == "virtual"
    named = configured(args) if not args.embedded or virtual_given else None
    if named is not None and is_virtual(named):
        return named, (f"running the ECU, the plant and the recorder in this process on {describe(named)} "
                       f"({VIRTUAL_REACH})")
    if args.embedded or (named is None and not default_bus_available()):
        return None, ("no vcan0 here and no bus named: " if not args.embedded else "") + (
            "running the ECU, the plant and the recorder in this process on python-can's virtual bus")
    cfg = named or resolve(args)
    return cfg, f"ECU and plant as two processes on {describe(cfg)}"


def passthrough_cycle(args) -> list[str]:
    """What is driven (add_cycle_args), as the plant process's arguments."""
    if args.course or args.course_file:
        out = ["--course", args.course] if args.course else ["--course-file", str(args.course_file)]
        out += ["--no-variation"] if args.no_variation else ["--driver-seed", str(args.driver_seed)]
    else:
        out = ["--cycle", args.cycle] if args.cycle else ["--cycle-file", str(args.cycle_file)]
    if args.duration is not None:
        out += ["--duration", str(args.duration)]
    return out


def passthrough_plant(args) -> list[str]:
    """The plant's set-up (add_plant_args), as the plant process's arguments."""
    # The physical set-up's arguments as they always were (a recorded run's stay comparable); any
    # other set-up by name, with the clutch only where it was given: the plant process resolves
    # the set-up's own clutch exactly as this process did (vehicle_sim.options.plant_options).
    setup = getattr(args, "setup", "physical")
    if setup == "physical":
        out = ["--no-sync" if args.sync is False else "--sync"]
    else:
        out = ["--setup", setup] + ([] if args.sync is None else ["--sync" if args.sync else "--no-sync"])
    for flag, val in (("--params", args.params), ("--hold-temperatures", args.hold_temperatures),
                      ("--ambient", args.ambient), ("--soc", args.soc)):
        if val is not None:
            out += [flag, str(val)]
    return out


def passthrough_calibration(args) -> list[str]:
    """The calibration files given (add_calibration_args), as the ECU process's arguments."""
    out = []
    for flag, val in (("--ecu-calibration", args.ecu_calibration), ("--motor-map", args.motor_map),
                      ("--predictor", getattr(args, "predictor", None))):
        if val:
            out += [flag, str(val)]
    return out


# -- list and grid values ------------------------------------------------------------
def expand_strategies(names: list[str]) -> list[str]:
    """BM1 BM13-BM20 -> BM1 BM13 BM14 ... BM20 (ranges of benchmark numbers)."""
    out: list[str] = []
    for n in names:
        a, sep, b = n.upper().partition("-")
        if sep and a.startswith("BM") and b.startswith("BM") and a[2:].isdigit() and b[2:].isdigit():
            lo, hi = int(a[2:]), int(b[2:])
            if lo > hi:
                raise UsageError(f"--strategies: empty range {n}")
            out += [f"BM{i}" for i in range(lo, hi + 1)]
        else:
            out.append(n.upper())
    return list(dict.fromkeys(out))


def grid_arg(flag: str, text: str | None) -> tuple[float, ...]:
    """START:STOP:STEP (STOP included) or a comma list, in Nm; at most MAX_GRID_POINTS values in GRID_NM."""
    if not text:
        return ()
    lo, hi = GRID_NM
    shown = text if len(text) <= 40 else text[:40] + "..."
    try:
        if ":" in text:
            a, b, st = (float(x) for x in text.split(":"))
            if not all(math.isfinite(x) for x in (a, b, st)) or st <= 0 or b < a:
                raise ValueError
            if a < lo or b > hi:
                raise UsageError(f"{flag} {shown}: hysteresis half-widths lie in {lo:g}..{hi:g} Nm")
            if not (b - a) / st < MAX_GRID_POINTS - 0.5:  # checked before it is counted: 1000/1e-300 is inf
                raise UsageError(f"{flag} {shown}: more than {MAX_GRID_POINTS} grid points")
            n = int(round((b - a) / st))
            vals = [a + i * st for i in range(n + 1) if a + i * st <= b + 1e-9]
        else:
            items = text.split(",")
            if len(items) > MAX_GRID_POINTS:
                raise UsageError(f"{flag} {shown}: {len(items)} values, more than {MAX_GRID_POINTS}")
            vals = [float(x) for x in items]
            if not all(math.isfinite(v) for v in vals):
                raise ValueError
    except UsageError:
        raise
    except ValueError:
        raise UsageError(f"{flag} {shown}: expected START:STOP:STEP with STEP > 0 or a comma list, in Nm") from None
    if any(v < lo for v in vals):
        raise UsageError(f"{flag} {shown}: hysteresis half-widths are >= 0 Nm")
    if any(v > hi for v in vals):
        raise UsageError(f"{flag} {shown}: hysteresis half-widths lie in {lo:g}..{hi:g} Nm")
    return tuple(round(v, 6) for v in vals)


def grid_type(flag: str):
    """An argparse ``type`` for --alpha/--beta: grid_arg's values, or its one-line reason."""
    def parse(text: str) -> tuple[float, ...]:
        try:
            return grid_arg(flag, text)
        except UsageError as exc:
            raise argparse.ArgumentTypeError(str(exc).removeprefix(f"{flag} ")) from None
    parse.__name__ = "grid"
    return parse


def float_list(flag: str, text: str, positive: bool = True, hi: float = math.inf, max_count: int = 100) -> list[float]:
    """A comma list of finite numbers (> 0 where ``positive``), each <= hi, at most max_count of them."""
    try:
        return number_list(0.0 if positive else -math.inf, hi, max_count, lo_open=positive)(text)
    except argparse.ArgumentTypeError as exc:
        raise UsageError(f"{flag} {exc}") from None
