"""The plant's command-line options and their resolvers: what is driven (a cycle or a
course) and the plant's set-up. Shared by the plant process (``python -m vehicle_sim``),
the rig (which parses the same options for the embedded plant) and the ``opener``
commands, so every program spells them the same way."""

from __future__ import annotations

import argparse
from pathlib import Path

from dbc.common.cli import MAX_DURATION_S, finite_float, positive_float, seed_int
from dbc.common.errors import UsageError
from vehicle_sim.driving.courses import CourseRun, TrackVariation, get_course, load_course_file
from vehicle_sim.driving.cycles import BUILTIN, Cycle, get_cycle, load_cycle_file
from vehicle_sim.plant.model import SETUPS, PlantOptions, thesis_options
from vehicle_sim.plant.parameters import load_params

# The plant's set-up from the command line (every program that runs the plant spells these alike).
AMBIENT_C = (-40.0, 60.0)          # automotive ambient: -40 °C cold start to 60 °C soak (the DBC's
                                   # ambient_c carries -40..62.3)
HELD_TEMPERATURE_C = (-40.0, 200.0)  # the motors' range (as optimize --init): insulation class H is 180 °C
# Lock-step: how long the plant waits for the EM's acknowledgement of a tick. At least one tick
# (10 ms: less cannot be met); at most a minute, 30 times the default 2 s - past that a lost ECU
# would stall the run for minutes before it is noticed.
ACK_TIMEOUT_S = (0.01, 60.0)


def ack_timeout():
    """An argparse ``type`` for --ack-timeout."""
    return finite_float(*ACK_TIMEOUT_S, unit="s")


def add_cycle_args(p: argparse.ArgumentParser, required: bool = True) -> None:
    g = p.add_mutually_exclusive_group(required=required)
    g.add_argument("--cycle", metavar="NAME", help=f"shipped cycle: {', '.join(BUILTIN)} (aliases urban, extraurban, highway)")
    g.add_argument("--cycle-file", metavar="FILE", type=Path, help="CSV with time_s,speed_kmh[,grade_pct]")
    g.add_argument("--course", metavar="N", help="a test-track course (1 fast, 2 tight with a mountain pass; ch. 5) "
                                                 "driven by position by a course driver")
    g.add_argument("--course-file", metavar="FILE", type=Path, help="a course of your own (TOML segments, as "
                                                                    "vehicle_sim/data/courses/)")
    p.add_argument("--driver-seed", metavar="N", type=seed_int(), default=0,
                   help="courses: the seed of this run's driver (late start, braking, slower sections; default 0)")
    p.add_argument("--no-variation", action="store_true", help="courses: the nominal driver, no variation")
    p.add_argument("--duration", metavar="S", type=positive_float(MAX_DURATION_S, "s"),
                   help="drive only the first S seconds")


def resolve_cycle(args: argparse.Namespace):
    if getattr(args, "course", None) or getattr(args, "course_file", None):
        course = load_course_file(args.course_file) if args.course_file else get_course(args.course)
        var = TrackVariation.none() if args.no_variation else TrackVariation(seed=args.driver_seed)
        cyc: Cycle | CourseRun = CourseRun(course, var)
    else:
        cyc = load_cycle_file(args.cycle_file) if args.cycle_file else get_cycle(args.cycle)
    if getattr(args, "duration", None) is not None:
        cyc = cyc.truncated(args.duration)
    return cyc


SETUP_HELP = ("the plant's set-up: physical (default: every effect our physics has) or thesis (the thesis's "
              "assumptions: efficiency maps with no draw at zero torque, eq. 3.4; 60 °C held, fig. 3.1; ideal "
              "clutch, §3.2; no auxiliaries, p. 80; docs/thesis_setup.md)")


def add_setup_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--setup", choices=SETUPS, default="physical", help=SETUP_HELP)


def add_plant_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--params", metavar="FILE", type=Path, help="plant parameter file (default: the shipped prototype)")
    add_setup_arg(p)
    # None: the set-up's own (physical on; thesis off, the ideal clutch of §3.2).
    p.add_argument("--sync", dest="sync", action=argparse.BooleanOptionalAction, default=None,
                   help="model the front clutch's speed synchronisation (default on, --setup thesis off; "
                        "--no-sync: ideal clutch of thesis §3.2; --setup thesis --sync: its §3.3.3 model)")
    p.add_argument("--hold-temperatures", metavar="C", type=finite_float(*HELD_TEMPERATURE_C, unit="°C"), default=None,
                   help="hold all motor temperatures at C °C (thesis ch. 3 uses 60, as --setup thesis does) instead "
                        "of running the thermal plant")
    p.add_argument("--ambient", metavar="C", type=finite_float(*AMBIENT_C, unit="°C"), default=None,
                   help="ambient temperature (default from the parameter file)")
    p.add_argument("--soc", metavar="X", type=soc_fraction(), default=None, help="initial state of charge, 0-1")


def soc_fraction():
    """An argparse ``type``: an initial state of charge in (0, 1]."""
    return finite_float(0.0, 1.0, lo_open=True)


def resolve_plant(args: argparse.Namespace):
    params = load_params(args.params)
    if args.soc is not None and not (0.0 < args.soc <= 1.0):
        raise UsageError(f"--soc must lie in (0, 1], got {args.soc:g}")
    return params, plant_options(args)


def plant_options(args: argparse.Namespace) -> PlantOptions:
    """The plant's options from add_plant_args's arguments: the set-up, with what was given explicitly on top."""
    setup = getattr(args, "setup", None) or "physical"
    sync = args.sync
    if setup == "thesis":
        held = {} if args.hold_temperatures is None else {"hold_temperatures_c": args.hold_temperatures}
        return thesis_options(sync=sync, ambient_c=args.ambient, initial_soc=args.soc, **held)
    return PlantOptions(sync=True if sync is None else sync, hold_temperatures_c=args.hold_temperatures,
                        ambient_c=args.ambient, initial_soc=args.soc)
