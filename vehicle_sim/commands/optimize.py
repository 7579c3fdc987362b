"""``opener optimize``: the temperature optimisation of ch. 4 - problem 4.3 on a cycle segment by SQP
(and DP), beside the chapter-3 splits."""

from __future__ import annotations

import argparse
from datetime import datetime
from pathlib import Path

from dbc.common.cli import MAX_DURATION_S, finite_float, number_list
from dbc.common.errors import EXIT_FAILED, OpenerError, UsageError
from firmware_py.core.calibration import load_calibration
from vehicle_sim.commands import progress
from vehicle_sim.commands.options import add_calibration_args
from vehicle_sim.driving.cycles import canonical_name, get_cycle
from vehicle_sim.loop.report import print_json
from vehicle_sim.options import AMBIENT_C, HELD_TEMPERATURE_C
from vehicle_sim.plant.model import SETUPS
from vehicle_sim.plant.parameters import load_params


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser("optimize", help="temperature optimisation of ch. 4: problem 4.3 on a cycle segment by SQP "
                                               "(and DP), beside the chapter-3 splits")
    p.add_argument("--cycle", metavar="NAME", help="the driving cycle (opener cycles lists them; default: the --scenario's)")
    p.add_argument("--from", dest="t_from", type=finite_float(0.0, MAX_DURATION_S, unit="s"), metavar="S",
                   help="segment start [s] (default 0)")
    p.add_argument("--to", dest="t_to", type=finite_float(0.0, MAX_DURATION_S, unit="s"), metavar="S",
                   help="segment end [s]")
    p.add_argument("--scenario", metavar="NAME", help="one of §4.6's four (fig. 4.9-4.12): ftp75, artemis-urban, "
                                                     "artemis-rural, artemis-motorway130 - segment and temperatures")
    p.add_argument("--init", metavar="Tf,Tr,Tc,Tfr,Trr", type=number_list(*HELD_TEMPERATURE_C, 5, unit="°C"),
                   help="initial T_f,stat, T_r,stat, T_cool and the held rotor temperatures T_f,rot, T_r,rot [°C]")
    p.add_argument("--ambient", type=finite_float(*AMBIENT_C, unit="°C"), default=25.0, metavar="C",
                   help="ambient temperature (default 25, §4.6)")
    p.add_argument("--hold-temperatures", action="store_true",
                   help="every temperature stays at its initial value and u_f <= 0.5 (the check of §4.5.2)")
    p.add_argument("--recuperation", choices=["both", "rear"],
                   help="which motors recuperate (default: both, §4.6; rear with --hold-temperatures, as ch. 3)")
    p.add_argument("--u0", type=finite_float(0.0, 1.0), default=0.5, metavar="U",
                   help="SQP's initial u_f in [0, 1] (default 0.5, the thesis's; fig. 4.8: 0.25)")
    p.add_argument("--declutch", action="store_true",
                   help="u_f = 0 decouples the front motor, as our vehicle does (default: both clutches closed, §4.5.2)")
    p.add_argument("--dp", action="store_true", help="also the global optimum by dynamic programming")
    p.add_argument("--multistart", action="store_true", help="also SQP from several initial guesses, the best kept")
    p.add_argument("--params", metavar="FILE", type=Path, help="plant parameter file")
    p.add_argument("--setup", choices=SETUPS, default="physical",
                   help="physical (default) or thesis: the thesis's EM model, a motor given no torque draws nothing "
                        "(eq. 3.4) and no inverter current limit (fig. 2.5); docs/thesis_setup.md")
    add_calibration_args(p)
    p.add_argument("--out", type=Path, metavar="DIR", help="output folder (default ./out/optimize_<cycle>_<segment>_<time>)")
    p.add_argument("--no-figures", action="store_true", help="tables and JSON only, no PNG figures")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    progress.add_progress_arg(p)
    p.set_defaults(func=_do_optimize)


def _do_optimize(args: argparse.Namespace) -> int:
    # Here, not at the top: both import scipy (~1 s), which the other commands do without.
    from vehicle_sim.bench.studies import optimize as opt
    from vehicle_sim.bench.studies import thermal_opt as to

    scen = None
    if args.scenario:
        key = canonical_name(args.scenario)
        if key not in to.SCENARIOS:
            raise UsageError(f"--scenario {args.scenario}: unknown (choose from {', '.join(to.SCENARIOS)})")
        scen = to.SCENARIOS[key]
    cycle = canonical_name(args.cycle) if args.cycle else (scen.cycle if scen else None)
    if cycle is None:
        raise UsageError("give --cycle NAME (with --from/--to) or --scenario NAME")
    get_cycle(cycle)
    t_from = args.t_from if args.t_from is not None else (scen.t_from if scen else 0.0)
    t_to = args.t_to if args.t_to is not None else (scen.t_to if scen else None)
    if t_to is None:
        raise UsageError("--to S: the segment's end (s)")
    if args.init:
        init = tuple(args.init)  # numbers in -40..200 °C (its argparse type)
        if len(init) != 5:
            raise UsageError(f"--init {','.join(f'{x:g}' for x in init)}: expected Tf_stat,Tr_stat,T_cool,Tf_rot,Tr_rot "
                             "in °C")
    elif scen:
        init = scen.init
    else:
        init = (60.0,) * 5 if args.hold_temperatures else (25.0,) * 5
    if any(not -40.0 <= x <= 200.0 for x in init):
        raise UsageError(f"--init: temperatures must lie in -40..200 °C, got {','.join(f'{x:g}' for x in init)}")
    params = load_params(args.params)
    cal = load_calibration(args.ecu_calibration, args.motor_map)
    o = cal.ecu.observer
    regen = args.recuperation or ("rear" if args.hold_temperatures else "both")
    try:
        prob = to.build_problem(cycle, t_from, t_to, init, args.ambient, params,
                                (o.alpha_per_s, o.beta_c_per_ws, o.gamma_per_s, o.delta_per_s),
                                hold=args.hold_temperatures, u_max=0.5 if args.hold_temperatures else 1.0,
                                both_regen=regen == "both", declutch=args.declutch, setup=args.setup)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    steps = opt.phases(args.dp, args.multistart) + ["writing"]
    out = args.out or Path("out") / f"optimize_{cycle}_{t_from:g}-{t_to:g}_{datetime.now().strftime('%Y%m%d-%H%M%S')}"
    # No simulated time here: a bar of the steps, the one under way named.
    with progress.counting(args, f"optimize {cycle} {t_from:g}-{t_to:g} s", len(steps), "steps") as bar:
        def phase(name: str) -> None:
            if name != steps[0]:
                bar.update()
            bar.set_postfix_str(name)
        res = opt.optimize(prob, cal.motor_map, args.u0, dp=args.dp, multistart=args.multistart, scenario=scen,
                           on_phase=phase)
        phase("writing")
        try:
            files = opt.write(res, out, figures=not args.no_figures)
        except OSError as exc:
            raise OpenerError(f"cannot write to {out}: {exc.strerror or exc}", EXIT_FAILED) from None
        bar.update()
    if args.json:
        print_json({**res.summary(), "files": [str(f) for f in files]})
    else:
        print(opt.text(res))
        for f in files:
            print(f"wrote {f}")
    return 0
