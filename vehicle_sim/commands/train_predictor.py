"""``opener train-predictor``: the switch predictor of §3.3 from scratch - data set,
leave-one-cycle-out table 3.5, weights for the ECU."""

from __future__ import annotations

import argparse
import sys
from datetime import datetime
from pathlib import Path

from dbc.common.cli import MAX_DURATION_S, MAX_SEED, number_list, positive_float, positive_int, seed_int
from dbc.common.errors import EXIT_FAILED, OpenerError, UsageError
from vehicle_sim.commands import progress
from vehicle_sim.commands.options import add_calibration_args, executor_from_args, jobs_type, resolve_calibration
from vehicle_sim.driving.cycles import canonical_name, get_cycle
from vehicle_sim.plant.model import PlantOptions
from vehicle_sim.plant.parameters import load_params

MAX_HIDDEN = 1000        # hidden units: 50 times the thesis's 20
MAX_RESTARTS = 100       # initialisations per network: 20 times the default 5
MAX_HORIZON_S = 60.0     # prediction interval: 10 times the thesis's longest (6 s)
MAX_LIST = 20            # data seeds or horizons: each multiplies the data runs or the networks trained


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser("train-predictor", help="the switch predictor of §3.3 from scratch: data set, "
                                                      "leave-one-cycle-out table 3.5, weights for the ECU")
    p.add_argument("--cycles", nargs="+", metavar="NAME", default=["ftp75", "artemis-urban", "artemis-rural",
                                                                   "artemis-motorway130"],
                   help="default: FTP-75 and the stand-ins for the AVL Urban, Extraurban and Highway cycles")
    p.add_argument("--seeds", default="0,1,2,3,4", metavar="S,S,...", type=number_list(0, MAX_SEED, MAX_LIST, integer=True),
                   help="driver seeds of the data runs (default 0,1,2,3,4)")
    p.add_argument("--horizons", default="2,4,6", metavar="N,N,...", type=number_list(0.0, MAX_HORIZON_S, MAX_LIST,
                                                                                       lo_open=True, unit="s"),
                   help="prediction intervals N [s] (default 2,4,6: the thesis's)")
    p.add_argument("--hidden", type=positive_int(MAX_HIDDEN), default=20, help="hidden sigmoid units (default 20, the thesis's)")
    p.add_argument("--restarts", type=positive_int(MAX_RESTARTS), default=5,
                   help="random initialisations per network; the best is kept (default 5)")
    p.add_argument("--seed", type=seed_int(), default=0, help="training seed (same seed, same weights; default 0)")
    p.add_argument("--sync", dest="sync", action=argparse.BooleanOptionalAction, default=True,
                   help="data runs with the clutch synchronisation (default on, as §3.3.3)")
    p.add_argument("--params", metavar="FILE", type=Path, help="plant parameter file")
    add_calibration_args(p)
    p.add_argument("--duration", type=positive_float(MAX_DURATION_S, "s"), metavar="S",
                   help="drive only the first S seconds of each cycle")
    p.add_argument("--out", type=Path, metavar="DIR", help="output folder (default ./out/predictor_<time>)")
    p.add_argument("--weights", type=Path, metavar="FILE",
                   help="where to write the weights (default <out>/predictor.npz; the ECU's: firmware_py/cal/predictor.npz)")
    p.add_argument("--jobs", type=jobs_type(), metavar="N", help="parallel data runs (default: one per CPU)")
    p.add_argument("--executor", choices=["local", "dask"], default="local",
                   help="local worker processes (default) or a Dask cluster, for the data set's simulations")
    p.add_argument("--scheduler", metavar="ADDR",
                   help="with --executor dask: an existing scheduler (tcp://host:8786); without, a LocalCluster")
    p.add_argument("--no-figures", action="store_true", help="tables, weights and JSON only, no PNG figures")
    progress.add_progress_arg(p)
    p.set_defaults(func=_do_train_predictor)


def _do_train_predictor(args: argparse.Namespace) -> int:
    # Here, not at the top: the training imports scipy (~1 s), which the other commands do without.
    from vehicle_sim.bench.studies import predictor_pipeline as pp

    cycles = [canonical_name(c) for c in args.cycles]
    for c in cycles:
        get_cycle(c)
    if len(cycles) < 2:
        raise UsageError("--cycles: leave-one-cycle-out needs at least two cycles")
    seeds, horizons = args.seeds, args.horizons  # checked by their argparse types
    if args.hidden < 1 or args.restarts < 1:
        raise UsageError("--hidden and --restarts must be >= 1")
    if args.duration is not None and args.duration <= 0:
        raise UsageError(f"--duration must be > 0, got {args.duration:g}")
    load_params(args.params)
    resolve_calibration(args)
    executor = executor_from_args(args)
    out = args.out or Path("out") / f"predictor_{datetime.now().strftime('%Y%m%d-%H%M%S')}"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OpenerError(f"cannot write to {out}: {exc.strerror or exc}", EXIT_FAILED) from None
    cfg = pp.TrainConfig(cycles=cycles, seeds=seeds, horizons=horizons, hidden=args.hidden, restarts=args.restarts,
                         seed=args.seed, options=PlantOptions(sync=args.sync, hold_temperatures_c=60.0),
                         out=out, weights=args.weights, params_path=str(args.params) if args.params else None,
                         ecu_path=str(args.ecu_calibration) if args.ecu_calibration else None,
                         map_path=str(args.motor_map) if args.motor_map else None,
                         duration_s=args.duration, figures=not args.no_figures)
    with progress.counting(args, "train-predictor", pp.steps(cfg), "steps") as bar:
        def step(what: str) -> None:
            bar.set_postfix_str(what, refresh=False)
            bar.update()
        say = progress.say_through(None if bar.disable else bar, lambda s: print(s, file=sys.stderr))
        # a TrainingError (too little data) ends the command with its code, 1
        tr = pp.run(cfg, executor, log=say, on_step=step)
    files = pp.write(tr)
    print(pp.table_3_5(tr))
    print(f"\n{sum(tr.samples.values())} samples over {len(horizons)} horizons; {len(tr.networks)} networks "
          f"in {tr.wall_s:.0f} s")
    for f in files:
        print(f"wrote {f}")
    return 0
