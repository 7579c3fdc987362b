"""``opener study``: the calibration study of chapter 3 - designs x cycles -> appendix-B tables,
fig. 3.6-3.10, a report against the thesis."""

from __future__ import annotations

import argparse
import sys
from datetime import datetime
from pathlib import Path

from dbc.common.cli import MAX_DURATION_S, finite_float, positive_float, seed_int
from dbc.common.errors import EXIT_FAILED, OpenerError, UsageError
from vehicle_sim.bench.studies import chapter3 as study
from vehicle_sim.commands.options import (
    add_calibration_args,
    add_executor_args,
    executor_from_args,
    expand_strategies,
    grid_type,
    jobs_type,
    resolve_calibration,
    strategy_name,
)
from vehicle_sim.driving.cycles import canonical_name, get_cycle
from vehicle_sim.loop.report import print_json
from vehicle_sim.options import AMBIENT_C, HELD_TEMPERATURE_C, add_setup_arg
from vehicle_sim.plant.model import PlantOptions, thesis_options
from vehicle_sim.plant.parameters import load_params


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser("study", help="the calibration study of chapter 3: designs x cycles -> appendix-B tables, "
                                            "fig. 3.6-3.10, a report against the thesis")
    p.add_argument("--preset", choices=["chapter3.2", "chapter3.3", "sync-sensitivity"],
                   help="chapter3.2 (default): BM1-BM20 on NEDC, FTP-75 and the AVL stand-ins, ideal clutch; "
                        "chapter3.3: synchronisation effects and the predictor (BM2, BM13, PRED2/4/6, PERFECT2/4/6 "
                        "on the four real-life cycles, --sync), tables 3.6-3.8, fig. 3.18/3.19; "
                        "sync-sensitivity: BM2, BM13, PRED4, PERFECT4 on those cycles and BM2, BM13 on course 2 "
                        "over a grid of synchronisation time and cost (--to-torque, --sync-power)")
    p.add_argument("--to-torque", nargs="+", metavar="S", type=positive_float(10.0, "s"),
                   help="sync-sensitivity: times from a synchronised rotor to torque, settle + engage "
                        "(default 0.45 1 2; the shipped plant 0.45)")
    p.add_argument("--sync-power", nargs="+", metavar="W", type=finite_float(0.0, 50000.0, unit="W"),
                   help="sync-sensitivity: power drawn on top while synchronising and engaging (default 0 3000 10000)")
    p.add_argument("--cycles", nargs="+", metavar="NAME",
                   help="default: NEDC, FTP-75 and the three stand-ins for the AVL cycles")
    p.add_argument("--strategies", nargs="+", metavar="BMx",
                   help="designs, ranges allowed (default BM1-BM20; BM5 is always run, ΔSOC_imp needs it); "
                        "PRED<N> the predictive designs, PERFECT<N> the perfect-prediction oracle")
    p.add_argument("--sync", dest="sync", action=argparse.BooleanOptionalAction, default=None,
                   help="the front clutch's speed synchronisation (default off: the ideal clutch of §3.2)")
    p.add_argument("--hold-temperatures", metavar="C", type=finite_float(*HELD_TEMPERATURE_C, unit="°C"), default=60.0,
                   help="motor temperatures held at C °C (default 60, as the thesis)")
    p.add_argument("--thermal", action="store_true", help="run the thermal plant instead of holding temperatures")
    p.add_argument("--ambient", metavar="C", type=finite_float(*AMBIENT_C, unit="°C"), default=None,
                   help="ambient temperature [°C] of the thermal plant (with --thermal; default the plant file's)")
    p.add_argument("--params", metavar="FILE", type=Path, help="plant parameter file")
    add_setup_arg(p)
    add_calibration_args(p)
    p.add_argument("--jobs", type=jobs_type(), metavar="N", help="parallel runs (default: one per CPU)")
    p.add_argument("--out", type=Path, metavar="DIR", help="output folder (default ./out/study_<time>)")
    p.add_argument("--duration", type=positive_float(MAX_DURATION_S, "s"), metavar="S",
                   help="drive only the first S seconds of each cycle")
    p.add_argument("--seed", type=seed_int(), default=0, help="the driver's pedal-jitter seed (same seed, same numbers; default 0)")
    p.add_argument("--alpha", metavar="A:B:STEP", type=grid_type("--alpha"), default=(),
                   help="sweep threshold hysteresis α over a grid (Nm), with --beta: a heat map of ΔSOC_imp and "
                        "switches/s (default: no sweep)")
    p.add_argument("--beta", metavar="A:B:STEP", type=grid_type("--beta"), default=(), help="β grid (Nm), e.g. 0:40:5 (default: no sweep)")
    p.add_argument("--no-held-out", action="store_true",
                   help="predictive designs use the ECU's network on every cycle (default: the one trained without it)")
    add_executor_args(p)
    p.add_argument("--no-figures", action="store_true", help="tables and report only")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar on stderr (there is none anyway where stderr is not a terminal)")
    p.add_argument("--json", action="store_true", help="print the results as one JSON object")
    p.set_defaults(func=_do_study)


def _do_study(args: argparse.Namespace) -> int:
    if args.preset == "sync-sensitivity":
        return _do_sync_sensitivity(args)
    if args.to_torque or args.sync_power:
        raise UsageError("--to-torque and --sync-power belong to --preset sync-sensitivity")
    preset = study.PRESETS[args.preset or "chapter3.2"]   # (--preset: one of its choices)
    args.cycles = args.cycles or preset["cycles"]
    args.strategies = args.strategies or preset["strategies"]
    args.sync = preset["sync"] if args.sync is None else args.sync
    cal = resolve_calibration(args)
    strategies = [strategy_name(cal, s) for s in expand_strategies(args.strategies)]
    for s_ in strategies:
        d = cal.design(s_) if s_ in cal.ecu.designs else None
        if d is not None and d.kind == "predictive" and cal.predictors is None:
            raise UsageError(f"{s_} needs the switch predictor's weights: run opener train-predictor or give --predictor")
    executor = executor_from_args(args)
    for c in args.cycles:
        get_cycle(canonical_name(c))  # unknown: one line now
    if args.jobs is not None and args.jobs < 1:
        raise UsageError(f"--jobs must be >= 1, got {args.jobs}")
    if args.duration is not None and args.duration <= 0:
        raise UsageError(f"--duration must be > 0, got {args.duration:g}")
    load_params(args.params)  # a malformed parameter file: one line now
    alphas, betas = args.alpha, args.beta
    if bool(alphas) != bool(betas):
        raise UsageError("an α/β sweep needs both --alpha and --beta")
    out = args.out or Path("out") / f"study_{datetime.now().strftime('%Y%m%d-%H%M%S')}"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OpenerError(f"cannot write to {out}: {exc.strerror or exc}", EXIT_FAILED) from None
    hold = None if args.thermal else args.hold_temperatures
    if args.setup == "thesis":
        opts = thesis_options(sync=args.sync, hold_temperatures_c=hold, ambient_c=args.ambient)
    else:
        opts = PlantOptions(sync=args.sync, hold_temperatures_c=hold, ambient_c=args.ambient)
    cfg = study.StudyConfig(cycles=list(args.cycles), strategies=strategies, options=opts, jobs=args.jobs, out=out,
                            params_path=str(args.params) if args.params else None,
                            ecu_path=str(args.ecu_calibration) if args.ecu_calibration else None,
                            map_path=str(args.motor_map) if args.motor_map else None,
                            predictor_path=str(args.predictor) if args.predictor else None,
                            duration_s=args.duration, seed=args.seed, figures=not args.no_figures,
                            alphas=alphas, betas=betas, held_out_predictor=not args.no_held_out)
    res = study.run(cfg, progress=not args.no_progress and not args.json and sys.stderr.isatty(), executor=executor)
    study.write(res)
    if args.json:
        print_json({"wall_s": res.wall_s, "out": str(out), "recommended": res.recommended,
                    "setup": study.setup_text(res.config), "files": [str(p) for p in res.files],
                    "runs": [{"cycle": c, "design": d, **m} for (c, d), m in sorted(res.results.items())]})
    else:
        print(study.summary_text(res))
    return 0


def _do_sync_sensitivity(args: argparse.Namespace) -> int:
    from vehicle_sim.bench.studies import sync_sensitivity as sens

    for flag, given in (("--strategies", args.strategies), ("--sync/--no-sync", args.sync is not None),
                        ("--setup thesis", args.setup != "physical"),
                        ("--alpha/--beta", args.alpha or args.beta), ("--thermal", args.thermal),
                        ("--no-held-out", args.no_held_out)):
        if given:
            raise UsageError(f"{flag} does not apply to --preset sync-sensitivity (it runs its own designs and set-up)")
    executor = executor_from_args(args)
    cycles = [canonical_name(c) for c in (args.cycles or sens.CYCLES)]
    for c in cycles:
        get_cycle(c)
    params = load_params(args.params)
    settle = params.clutch.sync_settle_time_s
    to_torque = tuple(args.to_torque or sens.TO_TORQUE_S)
    for t in to_torque:
        if t <= settle:
            raise UsageError(f"--to-torque {t:g}: must be above the settle time, {settle:g} s")
    resolve_calibration(args)
    out = args.out or Path("out") / f"sync_sensitivity_{datetime.now().strftime('%Y%m%d-%H%M%S')}"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OpenerError(f"cannot write to {out}: {exc.strerror or exc}", EXIT_FAILED) from None
    cfg = sens.SensitivityConfig(out=out, cycles=cycles, to_torque_s=to_torque,
                                 sync_power_w=tuple(args.sync_power if args.sync_power is not None else sens.SYNC_POWER_W),
                                 params_path=str(args.params) if args.params else None,
                                 ecu_path=str(args.ecu_calibration) if args.ecu_calibration else None,
                                 map_path=str(args.motor_map) if args.motor_map else None,
                                 predictor_path=str(args.predictor) if args.predictor else None,
                                 duration_s=args.duration, seed=args.seed, jobs=args.jobs, figures=not args.no_figures)
    res = sens.run(cfg, progress=not args.no_progress and not args.json and sys.stderr.isatty(), executor=executor)
    files = sens.write(res)
    if args.json:
        print_json({"wall_s": res.wall_s, "out": str(out), "files": [str(p) for p in files],
                    "runs": [{"to_torque_s": k[0][0], "sync_power_w": k[0][1], "drive": k[1], "design": k[2],
                              "driver_seed": k[3], **m} for k, m in sorted(res.runs.items(), key=lambda kv: str(kv[0]))]})
    else:
        print(sens.tables_text(res))
        print("wrote " + ", ".join(str(p) for p in files))
    return 0
