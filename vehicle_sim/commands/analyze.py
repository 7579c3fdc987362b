"""``opener analyze``: the distance-based analysis of MCAP logs of chapter 5 - ±2σ corridor, exclusion,
tables 5.1/5.2, fig. 5.2-5.5."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dbc import DbcError
from dbc.codec import load_codec
from dbc.common.cli import finite_float
from dbc.common.errors import EXIT_FAILED, OpenerError, UsageError
from vehicle_sim.bench.rig.config import LOG_DIR_RULE, log_dir
from vehicle_sim.bench.studies import track_analysis as ta
from vehicle_sim.bench.studies.track_report import format_summary, write_outputs
from vehicle_sim.commands import progress
from vehicle_sim.loop.report import print_json

STEP_M = (0.01, 100.0)     # distance step D_d: the thesis's 0.5 m / 50 .. x 200 (a course is 1-5 km)
SIGMA_FLOOR_KMH = (0.0, 100.0)


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser("analyze", help="distance-based analysis of MCAP logs (ch. 5): ±2σ corridor, exclusion, "
                                              "tables 5.1/5.2, fig. 5.2-5.5")
    p.add_argument("logs", nargs="+", type=Path, metavar="LOG", help="MCAP logs (any recorder's, with the signals)")
    p.add_argument("--step", type=finite_float(*STEP_M, unit="m"), default=0.5, metavar="M",
                   help="distance step D_d (default 0.5 m, §5.1)")
    p.add_argument("--dbc", type=Path, metavar="FILE", help="DBC to decode the frames (default dbc/opener.dbc)")
    p.add_argument("--signal", action="append", metavar="ROLE=MSG.SIG",
                   help="where a signal is (roles speed, voltage, current, u_f; default "
                        "VEH_Dynamics.vehicle_speed_kmh, BMS_Status.battery_voltage_v, BMS_Status.battery_current_a, "
                        "EM_Status.u_f)")
    p.add_argument("--label", action="append", metavar="NAME",
                   help="strategy of each log, in order (default: the log's metadata, else its file name)")
    p.add_argument("--reference", default="BM5", metavar="NAME", help="the strategy improvements are against (default BM5)")
    p.add_argument("--time", choices=("auto", "sim", "log"), default="auto",
                   help="time base: sim = lock-step ticks x 10 ms, log = the recorder's time; auto (the default): sim "
                        "where the log has ticks")
    p.add_argument("--sigma-floor", type=finite_float(*SIGMA_FLOOR_KMH, unit="km/h"), default=0.0, metavar="KMH",
                   help="lower bound on σ (km/h) where runs are nearly identical (default 0, the thesis)")
    p.add_argument("--out", type=Path, metavar="DIR", help=f"tables, CSV, JSON and plots (default analysis/ in {LOG_DIR_RULE})")
    p.add_argument("--no-plots", action="store_true", help="tables, CSV and JSON only, no PNG figures")
    p.add_argument("--quiet", action="store_true", help="no warnings on stderr")
    p.add_argument("--json", action="store_true", help="print one JSON list (a record per course)")
    progress.add_progress_arg(p)
    p.set_defaults(func=_do_analyze)


def check_analysis_signals(path, codec, signals: dict) -> None:
    """Before any log is read: the DBC has every signal the analysis reads, and where it has
    SIM_Sync (the lock-step time base), the signals the ticks are read from. DbcError: bad input, 2."""
    where = path or "dbc/opener.dbc"
    absent = [f"{m}.{s}" for m, s in signals.values() if m not in codec.by_name or s not in codec[m].signal_names]
    if absent:
        raise DbcError(f"{where}: the DBC has no {', '.join(absent)} (name others with --signal ROLE=Message.signal)")
    sync = codec.by_name.get("SIM_Sync")
    if sync is not None and not {"tick", "sync_flags"} <= set(sync.signal_names):
        raise DbcError(f"{where}: message SIM_Sync lacks its signals tick and sync_flags (the lock-step time base)")


def _do_analyze(args: argparse.Namespace) -> int:
    """Chapter 5's distance-based analysis of MCAP logs: corridor, exclusion, tables 5.1/5.2, fig. 5.2-5.5."""
    codec = load_codec(args.dbc)
    signals = dict(ta.SIGNALS)
    for spec in args.signal or []:
        role, ref = ta.parse_signal(spec)
        signals[role] = ref
    check_analysis_signals(args.dbc, codec, signals)
    if args.label and len(args.label) != len(args.logs):
        raise UsageError(f"--label: give one per log ({len(args.logs)}), got {len(args.label)}")
    warn = (lambda m: None) if args.quiet else ta.stderr_warn
    # A log that cannot be read (LogError) or analysed (AnalysisError: no frames, missing
    # signals, a vehicle that never moved) is refused input: both end the command with 2,
    # as replay does, through the top-level handler.
    out = args.out or (log_dir() / "analysis")
    bar = progress.counting(args, "analyze", len(args.logs), "steps")
    warn = progress.say_through(None if bar.disable else bar, warn)
    # The steps, for the bar: each log read, each course analysed, each course's outputs written.
    with bar:
        runs = []
        for i, p in enumerate(args.logs):
            bar.set_postfix_str(f"reading {p.name}")
            runs.append(ta.read_run(p, codec, signals, args.time, args.label[i] if args.label else None, warn=warn))
            bar.update()
        groups = ta.group_by_course(runs)
        bar.total += 2 * len(groups)
        results = []
        for course, g in groups.items():
            bar.set_postfix_str(f"analysing {course}")
            results.append(ta.analyse(g, args.step, sigma_floor_ms=args.sigma_floor / 3.6, warn=warn))
            bar.update()
        written = []
        try:
            for a in results:
                bar.set_postfix_str(f"writing {a.course}" + (" (plots)" if not args.no_plots else ""))
                written += write_outputs(a, out, args.reference, plots=not args.no_plots)
                bar.update()
        except OSError as exc:
            raise OpenerError(f"cannot write to {out}: {exc.strerror or exc}", EXIT_FAILED) from None
    # What a log lacks comes first: every figure below is computed across the holes.
    for r in runs:
        if r.lacks:
            print(f"{'INCOMPLETE LOG' if r.incomplete else 'WARNING'}: {r.path}: {r.lacks}",
                  file=sys.stderr if args.json else sys.stdout)
    if args.json:
        print_json([{"course": a.course, "step_m": a.step_m, "length_m": float(a.s[-1]), "table": a.table(args.reference),
                     "runs": [r.__dict__ for r in a.rows], "notes": a.notes} for a in results])
    else:
        for a in results:
            print(format_summary(a, args.reference))
            print()
        print(f"written: {', '.join(str(p) for p in written)}")
    return 0
