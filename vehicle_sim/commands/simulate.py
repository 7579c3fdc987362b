"""``opener simulate``: one offline run, the ECU (--strategy) or a reference policy against the plant."""

from __future__ import annotations

import argparse
import time

from vehicle_sim.bench.offline.ecu_adapter import ecu_factory
from vehicle_sim.bench.offline.simulate import JSON_KEYS, add_thesis, policy_factory, simulate
from vehicle_sim.commands import progress
from vehicle_sim.commands.options import add_calibration_args, resolve_calibration, strategy_name
from vehicle_sim.loop.report import format_report, print_json
from vehicle_sim.options import add_cycle_args, add_plant_args, resolve_cycle, resolve_plant


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser("simulate", help="one offline run: the ECU (--strategy) or a reference policy against the plant")
    add_cycle_args(p)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--strategy", metavar="BMx",
                   help="run the real ECU code in-process with this design (BM1-BM20, BM13T, or any in the calibration)")
    g.add_argument("--policy", choices=("fifty", "oracle"), default="fifty",
                   help="bench reference instead of the ECU: fifty = 50:50, oracle = the plant's own optimum "
                        "(default fifty, when no --strategy is given)")
    add_plant_args(p)
    add_calibration_args(p)
    p.add_argument("--no-reference", action="store_true", help="skip the BM5 reference run (no ΔSOC_imp)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    progress.add_progress_arg(p)
    p.set_defaults(func=_do_simulate)


def _do_simulate(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    cyc = resolve_cycle(args)
    params, opts = resolve_plant(args)
    name = args.strategy or args.policy
    ref_bar = progress.Later(args, f"{cyc.name} BM5 reference", cyc.duration_s)
    try:
        with progress.bar(args, f"{cyc.name} {name}", cyc.duration_s) as bar:
            ref_bar.after = bar
            if args.strategy:
                cal = resolve_calibration(args)
                name = strategy_name(cal, args.strategy)
                out = simulate(cyc, params, opts, ecu_factory(cal, name), name, label_key="strategy",
                               reference=not args.no_reference, make_reference=ecu_factory(cal, "BM5"),
                               on_progress=bar, on_reference_progress=ref_bar.callback)
                label_key = "strategy"
            else:
                out = simulate(cyc, params, opts, policy_factory(args.policy), args.policy,
                               reference=not args.no_reference, on_progress=bar,
                               on_reference_progress=ref_bar.callback)
                label_key = "policy"
                if args.policy == "fifty":
                    out.report["policy_why"] = "default: the bench's 50:50 = BM5; --strategy BMx runs the ECU"
    finally:
        ref_bar.close()
    m = out.report
    if args.no_reference:
        m["reference_why"] = "--no-reference"
    add_thesis(m, cyc.name, name, opts.sync, whole=args.duration is None and not args.cycle_file)
    m["wall_total_s"] = time.perf_counter() - t0  # the whole command: run, reference, set-up
    if args.json:
        obj = {k: m.get(k) for k in JSON_KEYS if k in m or k not in ("policy", "strategy")}
        obj.update({k: v for k, v in m.items() if k not in obj})
        print_json(obj)
    else:
        print(format_report(out.report, cyc, label_key))
    return 0
