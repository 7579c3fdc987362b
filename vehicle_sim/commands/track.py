"""``opener track``: the test-track runs of chapter 5 - seeded drivers on course 1 or 2, lock-step,
clutch synchronisation on, one MCAP log per run."""

from __future__ import annotations

import argparse
from pathlib import Path

from dbc.bus.opening import open_bus
from dbc.bus.options import add_bus_args
from dbc.common.cli import MAX_SEED, finite_float, positive_int, seed_int
from dbc.common.errors import EXIT_LOG_LOST, EXIT_OK, UsageError
from vehicle_sim.bench.rig.config import LOG_DIR_RULE
from vehicle_sim.bench.rig.track import TrackRequest, run_track, track_log_dir
from vehicle_sim.commands import progress
from vehicle_sim.commands.options import (
    SignalStop,
    add_calibration_args,
    choose_bus,
    passthrough_calibration,
    passthrough_plant,
    resolve_calibration,
    strategy_name,
)
from vehicle_sim.driving.courses import get_course, load_course_file, plan_duration_s, speed_plan
from vehicle_sim.loop.report import print_json
from vehicle_sim.options import AMBIENT_C, ack_timeout, add_setup_arg, resolve_plant, soc_fraction

MAX_RUNS = 100  # each run drives a whole course in lock-step (minutes); the thesis drove 3


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser("track", help="test-track runs of chapter 5: seeded drivers on course 1 or 2, lock-step, "
                                            "clutch synchronisation on, one MCAP log per run")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--course", metavar="N", help="1 (fast, radii 54-100 m) or 2 (tight, mountain pass)")
    g.add_argument("--course-file", metavar="FILE", type=Path, help="a course of your own (TOML segments)")
    p.add_argument("--strategy", metavar="BMx", required=True, help="ECU design (the thesis: BM5, BM2, BM13)")
    p.add_argument("--runs", type=positive_int(MAX_RUNS), default=3, metavar="N", help="runs (default 3, as the thesis)")
    p.add_argument("--seed", type=seed_int(), default=1, metavar="S",
                   help="driver seed of the first run; run i gets S+i-1 (same seed, same drivers for every strategy; "
                        "default 1)")
    add_bus_args(p)
    p.add_argument("--embedded", action="store_true", help="all in this process on python-can's virtual bus")
    p.add_argument("--log-dir", type=Path, metavar="DIR", help=f"where the logs go (default track/ in {LOG_DIR_RULE})")
    p.add_argument("--ack-timeout", type=ack_timeout(), default=2.0, metavar="S", help="lock-step: wait this long for the ECU's acknowledgement of a tick before its first retry (default 2)")
    p.add_argument("--params", metavar="FILE", type=Path, help="plant parameter file")
    add_setup_arg(p)
    p.add_argument("--ambient", metavar="C", type=finite_float(*AMBIENT_C, unit="°C"), default=None,
                   help="ambient temperature")
    p.add_argument("--soc", metavar="X", type=soc_fraction(), default=None, help="initial state of charge, 0-1")
    add_calibration_args(p)
    p.add_argument("--json", action="store_true", help="print one JSON list (a record per run)")
    progress.add_progress_arg(p)
    p.set_defaults(func=_do_track)


def _do_track(args: argparse.Namespace) -> int:
    """Chapter 5's test-track runs: --runs seeded drivers on a course, one MCAP log each."""
    course = load_course_file(args.course_file) if args.course_file else get_course(args.course)
    if args.runs < 1:
        raise UsageError(f"--runs must be >= 1, got {args.runs}")
    if args.seed + args.runs - 1 > MAX_SEED:
        raise UsageError(f"--seed {args.seed} with --runs {args.runs}: the last run's seed passes {MAX_SEED}")
    cal = resolve_calibration(args)
    strategy = strategy_name(cal, args.strategy)
    # Chapter 5: "clutch control with synchronization ... was active during all test runs", in either set-up.
    args.sync, args.hold_temperatures, args.ambient, args.soc = True, None, args.ambient, args.soc
    resolve_plant(args)
    bus_cfg, note = choose_bus(args)
    if bus_cfg is not None:
        open_bus(bus_cfg).shutdown()  # one-line error now if it cannot be opened
    cal_args = passthrough_calibration(args)
    req = TrackRequest(["--course-file", str(args.course_file)] if args.course_file else ["--course", args.course],
                       course.name, strategy, args.runs, args.seed, bus_cfg, args.log_dir or track_log_dir(), cal_args,
                       passthrough_plant(args), args.ack_timeout)
    say = (lambda line: None) if args.json else (lambda line: print(line, flush=True))
    seeds = f"driver seeds {args.seed}-{args.seed + args.runs - 1}" if args.runs > 1 else f"driver seed {args.seed}"
    say(f"opener track: {course.name} ({course.length_m:.0f} m), {strategy}, {args.runs} run{'s' * (args.runs > 1)}, "
        f"{seeds}, lock-step, clutch synchronisation on; {note}")
    # The bar's total: the nominal driver's time a run (the seeded ones differ by seconds).
    planned_s = plan_duration_s(speed_plan(course)) * args.runs
    with SignalStop() as sig, progress.bar(args, f"{course.name} {strategy} x{args.runs}", planned_s,
                                           "of the runs (planned)") as bar:
        # a RigError (the run could not go on) ends the command with its code, 1
        reps = run_track(req, sig.event, progress.say_through(bar, say), on_progress=bar)
    if args.json:
        print_json([{k: r.get(k) for k in ("run", "driver_seed", "strategy", "duration_s", "distance_km",
                                           "energy_kwh", "switches", "min_dt_s", "course_completed", "log",
                                           "recording_error", "recorder_missed_frames", "topology", "bus")}
                    for r in reps])
    else:
        logs = " ".join(r["log"] for r in reps)
        say(f"analyse with: opener analyze {logs}")
    bad = any(r.get("recording_error") for r in reps)
    return EXIT_LOG_LOST if bad else sig.status(EXIT_OK)
