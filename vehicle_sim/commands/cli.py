"""`opener`: the command line of the rig.

Every expected failure (bad cycle, bad parameter file, ...) ends in one line
on stderr and a non-zero exit; a traceback means a bug.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any, Callable

from dbc import DbcError
from dbc.errors import UsageError
from vehicle_sim.loop.report import print_json
from vehicle_sim.options import add_cycle_args, add_plant_args, resolve_cycle, resolve_plant
from dbc.bus import BusError
from firmware_py.shell import OneLineParser
from dbc.faults import FaultError
from firmware_py.calibration import CalibrationError

from vehicle_sim.bench.offline.executors import ExecutorError
from vehicle_sim.bench.logs.mcap_log import RecordingError

from vehicle_sim.driving.courses import CourseError
from vehicle_sim.driving.cycles import BUILTIN, CycleError, get_cycle, list_cycles, load_cycle_file
from vehicle_sim.plant.parameters import ParameterError, load_params
from vehicle_sim.plant.model import PlantOptions

EXIT_USAGE = 2
EXIT_RECORDING = 4  # the run went on, but its MCAP log is missing or incomplete (recording_error)


CliError = UsageError  # the commands' bad-value error (exit 2)




# -- commands ----------------------------------------------------------------------
def cmd_cycles(args: argparse.Namespace) -> int:
    cycles = list_cycles()
    if args.json:
        print_json([{"name": c.name, "duration_s": c.duration_s, "distance_km": c.distance_km,
                     "max_speed_kmh": c.max_speed_kmh, "stand_in_for": c.stand_in_for or None,
                     "source": c.source} for c in cycles])
        return 0
    print(f"{'cycle':22s} {'duration':>9s} {'distance':>9s} {'v_max':>9s}  notes")
    for c in cycles:
        note = f"stand-in for {c.stand_in_for}, with grade" if c.stand_in_for else c.description
        print(f"{c.name:22s} {c.duration_s:7.0f} s {c.distance_km:6.2f} km {c.max_speed_kmh:5.1f} km/h  {note}")
    return 0


def add_calibration_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--ecu-calibration", metavar="FILE", type=Path, default=None,
                   help="ECU calibration (default firmware_py/cal/ecu.toml)")
    p.add_argument("--motor-map", metavar="FILE", type=Path, default=None,
                   help="generated split tables (default firmware_py/cal/motor_map.npz)")
    p.add_argument("--predictor", metavar="FILE", type=Path, default=None,
                   help="switch-predictor weights for the predictive designs (default firmware_py/cal/predictor.npz; "
                        "opener train-predictor makes them)")


def resolve_calibration(args: argparse.Namespace):
    from firmware_py.calibration import load_calibration

    cal = load_calibration(args.ecu_calibration, args.motor_map, getattr(args, "predictor", None))
    if getattr(args, "strategy", None):
        cal.design(args.strategy)  # unknown strategy: one-line error now, not mid-run
    return cal


def strategy_name(cal, name: str) -> str:
    from vehicle_sim.bench.studies.designs import with_design

    return with_design(cal, name.upper()).design(name).name


def cmd_simulate(args: argparse.Namespace) -> int:
    from vehicle_sim.bench.offline.simulate import JSON_KEYS, format_report, policy_factory, simulate

    cyc = resolve_cycle(args)
    params, opts = resolve_plant(args)
    if args.strategy:
        from vehicle_sim.bench.offline.ecu_adapter import ecu_factory

        cal = resolve_calibration(args)
        name = strategy_name(cal, args.strategy)
        out = simulate(cyc, params, opts, ecu_factory(cal, name), name, label_key="strategy",
                       reference=not args.no_reference, make_reference=ecu_factory(cal, "BM5"))
        label_key = "strategy"
    else:
        out = simulate(cyc, params, opts, policy_factory(args.policy), args.policy, reference=not args.no_reference)
        label_key = "policy"
    if args.json:
        m = out.report
        obj = {k: m.get(k) for k in JSON_KEYS if k in m or k not in ("policy", "strategy")}
        obj.update({k: v for k, v in m.items() if k not in obj})
        print_json(obj)
    else:
        print(format_report(out.report, cyc, label_key))
    return 0


def choose_bus(args) -> tuple[dict | None, str]:
    """The rig's bus: the one named (-i/-c or python-can's config), else vcan0 where it
    exists, else None - the ECU, the plant and the recorder in one process on python-can's
    virtual bus (the same lock-step protocol). Also a line saying which."""
    from dbc import bus as busmod

    named = None if args.embedded else busmod.configured(args)
    if args.embedded or (named is None and not busmod.default_bus_available()):
        return None, ("no vcan0 here and no bus named: " if not args.embedded else "") + (
            "running the ECU, the plant and the recorder in this process on python-can's virtual bus")
    cfg = named or busmod.resolve(args)
    return cfg, f"ECU and plant as two processes on {busmod.describe(cfg)}"


def _passthrough_cycle(args) -> list[str]:
    if args.course or args.course_file:
        out = ["--course", args.course] if args.course else ["--course-file", str(args.course_file)]
        out += ["--no-variation"] if args.no_variation else ["--driver-seed", str(args.driver_seed)]
    else:
        out = ["--cycle", args.cycle] if args.cycle else ["--cycle-file", str(args.cycle_file)]
    if args.duration is not None:
        out += ["--duration", str(args.duration)]
    return out


def _passthrough_plant(args) -> list[str]:
    out = ["--sync" if args.sync else "--no-sync"]
    for flag, val in (("--params", args.params), ("--hold-temperatures", args.hold_temperatures),
                      ("--ambient", args.ambient), ("--soc", args.soc)):
        if val is not None:
            out += [flag, str(val)]
    return out


def cmd_run(args: argparse.Namespace) -> int:
    import signal
    import threading

    from dbc import bus as busmod

    from vehicle_sim.bench.rig import session as rig
    from vehicle_sim.bench.offline.simulate import JSON_KEYS, format_report

    cyc = resolve_cycle(args)          # validate everything before starting anything
    params, opts = resolve_plant(args)
    cal = resolve_calibration(args)
    strategy = strategy_name(cal, args.strategy or cal.ecu.strategy)
    cfg_bus, note = choose_bus(args)
    log_path = args.log or rig.default_log_path(cyc.name, strategy, args.mode)
    cal_args = []
    if args.ecu_calibration:
        cal_args += ["--ecu-calibration", str(args.ecu_calibration)]
    if args.motor_map:
        cal_args += ["--motor-map", str(args.motor_map)]
    if getattr(args, "predictor", None):
        cal_args += ["--predictor", str(args.predictor)]
    from dbc import load_database
    from dbc.codec import Codec
    from dbc.faults import faults_from_args

    codec = Codec(load_database(args.dbc))  # a malformed DBC: one line now, not in a child
    faults_from_args(args.fault, args.scenario, codec)  # so is a bad fault spec
    fault_args = [a for spec in (args.fault or []) for a in ("--fault", spec)]
    if args.scenario:
        fault_args += ["--scenario", str(args.scenario)]
    cfg = rig.RigConfig(_passthrough_cycle(args), _passthrough_plant(args), cal_args, strategy, args.mode, cfg_bus,
                        log_path, args.ack_timeout, fault_args=fault_args, dbc=args.dbc)
    if not args.json:
        print(f"opener run: {note}", flush=True)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *a: stop.set())
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    try:
        if cfg_bus is None:
            rep = rig.run_embedded(cfg, stop)
        else:
            busmod.open_bus(cfg_bus).shutdown()  # one-line error now if it cannot be opened
            rep = rig.run_two_process(cfg, stop)
    except rig.RigError as exc:
        raise CliError(str(exc), 1) from None
    rep["plant"] = f"{params.meta.name} {params.meta.version}"
    rep["sync"], rep["hold_temperatures_c"] = opts.sync, opts.hold_temperatures_c
    dur = rep.get("duration_s") or cyc.duration_s
    rep["real_time_factor"] = dur / rep["wall_s"] if rep.get("wall_s") else None
    if args.json:
        obj = {k: rep.get(k) for k in JSON_KEYS if k != "policy"}
        obj.update({k: v for k, v in rep.items() if k not in obj})
        print_json(obj)
    else:
        from vehicle_sim.driving.cycles import Cycle

        shown = cyc.truncated(dur) if rep.get("stopped_early") else cyc
        print(format_report(rep, shown, "strategy"))
        print(f"  mode                       {args.mode}, {rep['topology']} on {rep['bus']}")
        print(f"  frames                     plant sent {rep['plant_tx_frames']}, ECU sent {rep.get('ecu_tx_frames', '?')}, "
              f"recorded {rep['recorded_frames']} (+{rep['recorded_states']} ECU states)")
        if args.mode == "realtime":
            print(f"  ECU timing                 lateness p50 {rep.get('ecu_lateness_p50_us', float('nan')):.0f} us, "
                  f"p99 {rep.get('ecu_lateness_p99_us', float('nan')):.0f} us, max {rep.get('ecu_lateness_max_us', float('nan')):.0f} us, "
                  f"overruns {rep.get('ecu_overruns')}")
        for line in supervision_lines(rep, args.fault, args.scenario):
            print(line)
        if rep.get("stopped_early"):
            print("  stopped early (signal): the report covers the part driven")
        if rep.get("recording_error"):
            print(f"  RECORDING: {rep['recording_error']}")
        if rep.get("recorder_missed_frames"):
            print(f"  RECORDING: the recorder missed {rep['recorder_missed_frames']} frames (its receive queue overflowed)")
        print(f"log: {rep['log']}" + (" (incomplete)" if rep.get("recording_error") else ""))
    # The run itself is reported; a log that is missing or cut short is still a failure of the job.
    return EXIT_RECORDING if rep.get("recording_error") else 0


def supervision_lines(rep: dict, faults, scenario) -> list[str]:
    """What the supervision on both sides saw, for the human report (nothing when all was well)."""
    def counts(d: dict) -> str:
        return ", ".join(f"{k} {v}" for k, v in sorted(d.items()))

    lines = []
    if faults or scenario:
        spec = ", ".join(faults or []) + (f" + scenario {scenario}" if scenario else "")
        done = {**{f"plant {k}": v for k, v in (rep.get("plant_faults") or {}).items() if k != "onset_s"},
                **{f"ECU {k}": v for k, v in (rep.get("ecu_faults") or {}).items() if k != "onset_s"}}
        lines.append(f"  faults injected            {spec}" + (f" ({counts(done)})" if done else ""))
    rej = rep.get("ecu_rejected") or {}
    if rej:
        lines.append("  ECU supervision            " + "; ".join(f"{m}: {counts(c)}" for m, c in sorted(rej.items())))
    plant = []
    if rep.get("command_timeouts"):
        plant.append(f"commands timed out {rep['command_timeouts']}x, traction off for {rep['command_timeout_ticks']} ticks")
    if rep.get("command_rejects"):
        plant.append("EM_TorqueCmd rejected: " + counts(rep["command_rejects"]))
    if rep.get("status_rejects"):
        plant.append("EM_Status rejected: " + counts(rep["status_rejects"]))
    if rep.get("torque_commands_clamped"):
        plant.append(f"{rep['torque_commands_clamped']} commands beyond the envelope clamped")
    if plant:
        lines.append("  plant supervision          " + "; ".join(plant))
    sends = rep.get("send_retries", 0) + (rep.get("ecu_send_retries") or 0)
    dropped = rep.get("send_dropped", 0)
    if sends or dropped:
        lines.append(f"  bus                        {sends} sends retried, {dropped} plant frames given up")
    return lines


def expand_strategies(names: list[str]) -> list[str]:
    """BM1 BM13-BM20 -> BM1 BM13 BM14 ... BM20 (ranges of benchmark numbers)."""
    out: list[str] = []
    for n in names:
        a, sep, b = n.upper().partition("-")
        if sep and a.startswith("BM") and b.startswith("BM") and a[2:].isdigit() and b[2:].isdigit():
            lo, hi = int(a[2:]), int(b[2:])
            if lo > hi:
                raise CliError(f"--strategies: empty range {n}")
            out += [f"BM{i}" for i in range(lo, hi + 1)]
        else:
            out.append(n.upper())
    return list(dict.fromkeys(out))


def grid_arg(flag: str, text: str | None) -> tuple[float, ...]:
    """START:STOP:STEP (STOP included) or a comma list, in Nm."""
    if not text:
        return ()
    try:
        if ":" in text:
            a, b, st = (float(x) for x in text.split(":"))
            if st <= 0 or b < a:
                raise ValueError
            n = int(round((b - a) / st))
            vals = [a + i * st for i in range(n + 1) if a + i * st <= b + 1e-9]
        else:
            vals = [float(x) for x in text.split(",")]
    except ValueError:
        raise CliError(f"{flag} {text}: expected START:STOP:STEP with STEP > 0 or a comma list, in Nm") from None
    if any(v < 0 for v in vals):
        raise CliError(f"{flag} {text}: hysteresis half-widths are >= 0 Nm")
    return tuple(round(v, 6) for v in vals)


def cmd_study(args: argparse.Namespace) -> int:
    from datetime import datetime

    from vehicle_sim.bench.studies import chapter3 as study
    from vehicle_sim.driving.cycles import canonical_name

    preset = study.PRESETS.get(args.preset or "chapter3.2")
    args.cycles = args.cycles or preset["cycles"]
    args.strategies = args.strategies or preset["strategies"]
    args.sync = preset["sync"] if args.sync is None else args.sync
    cal = resolve_calibration(args)
    strategies = [strategy_name(cal, s) for s in expand_strategies(args.strategies)]
    for s_ in strategies:
        d = cal.design(s_) if s_ in cal.ecu.designs else None
        if d is not None and d.kind == "predictive" and cal.predictors is None:
            raise CliError(f"{s_} needs the switch predictor's weights: run opener train-predictor or give --predictor")
    executor = _executor(args)
    for c in args.cycles:
        get_cycle(canonical_name(c))  # unknown: one line now
    if args.jobs is not None and args.jobs < 1:
        raise CliError(f"--jobs must be >= 1, got {args.jobs}")
    if args.duration is not None and args.duration <= 0:
        raise CliError(f"--duration must be > 0, got {args.duration:g}")
    load_params(args.params)  # a malformed parameter file: one line now
    alphas, betas = grid_arg("--alpha", args.alpha), grid_arg("--beta", args.beta)
    if bool(alphas) != bool(betas):
        raise CliError("an α/β sweep needs both --alpha and --beta")
    out = args.out or Path("out") / f"study_{datetime.now().strftime('%Y%m%d-%H%M%S')}"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CliError(f"cannot write to {out}: {exc.strerror or exc}", 1) from None
    opts = PlantOptions(sync=args.sync, hold_temperatures_c=None if args.thermal else args.hold_temperatures,
                        ambient_c=args.ambient)
    cfg = study.StudyConfig(cycles=list(args.cycles), strategies=strategies, options=opts, jobs=args.jobs, out=out,
                            params_path=str(args.params) if args.params else None,
                            ecu_path=str(args.ecu_calibration) if args.ecu_calibration else None,
                            map_path=str(args.motor_map) if args.motor_map else None,
                            predictor_path=str(args.predictor) if args.predictor else None,
                            duration_s=args.duration, seed=args.seed, figures=not args.no_figures,
                            alphas=alphas, betas=betas, held_out_predictor=not args.no_held_out)
    res = study.run(cfg, progress=not args.no_progress and not args.json, executor=executor)
    study.write(res)
    if args.json:
        print_json({"wall_s": res.wall_s, "out": str(out), "recommended": res.recommended,
                    "setup": study.setup_text(res.config), "files": [str(p) for p in res.files],
                    "runs": [{"cycle": c, "design": d, **m} for (c, d), m in sorted(res.results.items())]})
    else:
        print(study.summary_text(res))
    return 0


def _executor(args):
    from vehicle_sim.bench.offline.executors import make_executor

    if args.jobs is not None and args.jobs < 1:
        raise CliError(f"--jobs must be >= 1, got {args.jobs}")
    if args.scheduler and args.executor != "dask":
        raise CliError("--scheduler needs --executor dask")
    return make_executor(args.executor, args.jobs, args.scheduler)


def _float_list(flag: str, text: str, positive: bool = True) -> list[float]:
    try:
        vals = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise CliError(f"{flag} {text}: expected a comma list of numbers") from None
    if not vals or (positive and any(v <= 0 for v in vals)):
        raise CliError(f"{flag} {text}: expected numbers > 0")
    return vals


def cmd_train_predictor(args: argparse.Namespace) -> int:
    from datetime import datetime

    from vehicle_sim.bench.studies import predictor_pipeline as pp
    from vehicle_sim.driving.cycles import canonical_name

    cycles = [canonical_name(c) for c in args.cycles]
    for c in cycles:
        get_cycle(c)
    if len(cycles) < 2:
        raise CliError("--cycles: leave-one-cycle-out needs at least two cycles")
    try:
        seeds = [int(x) for x in args.seeds.split(",") if x.strip()]
    except ValueError:
        raise CliError(f"--seeds {args.seeds}: expected a comma list of integers") from None
    if not seeds:
        raise CliError("--seeds: at least one driver seed")
    horizons = _float_list("--horizons", args.horizons)
    if args.hidden < 1 or args.restarts < 1:
        raise CliError("--hidden and --restarts must be >= 1")
    if args.duration is not None and args.duration <= 0:
        raise CliError(f"--duration must be > 0, got {args.duration:g}")
    load_params(args.params)
    resolve_calibration(args)
    executor = _executor(args)
    out = args.out or Path("out") / f"predictor_{datetime.now().strftime('%Y%m%d-%H%M%S')}"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CliError(f"cannot write to {out}: {exc.strerror or exc}", 1) from None
    cfg = pp.TrainConfig(cycles=cycles, seeds=seeds, horizons=horizons, hidden=args.hidden, restarts=args.restarts,
                         seed=args.seed, options=PlantOptions(sync=args.sync, hold_temperatures_c=60.0),
                         out=out, weights=args.weights, params_path=str(args.params) if args.params else None,
                         ecu_path=str(args.ecu_calibration) if args.ecu_calibration else None,
                         map_path=str(args.motor_map) if args.motor_map else None,
                         duration_s=args.duration, figures=not args.no_figures)
    try:
        tr = pp.run(cfg, executor)
    except pp.TrainingError as exc:
        raise CliError(str(exc), 1) from None
    files = pp.write(tr)
    print(pp.table_3_5(tr))
    print(f"\n{sum(tr.samples.values())} samples over {len(horizons)} horizons; {len(tr.networks)} networks "
          f"in {tr.wall_s:.0f} s")
    for f in files:
        print(f"wrote {f}")
    return 0


def cmd_optimize(args: argparse.Namespace) -> int:
    from datetime import datetime

    from firmware_py.calibration import load_calibration

    from vehicle_sim.bench.studies import optimize as opt
    from vehicle_sim.bench.studies import thermal_opt as to
    from vehicle_sim.driving.cycles import canonical_name

    scen = None
    if args.scenario:
        key = canonical_name(args.scenario)
        if key not in to.SCENARIOS:
            raise CliError(f"--scenario {args.scenario}: unknown (choose from {', '.join(to.SCENARIOS)})")
        scen = to.SCENARIOS[key]
    cycle = canonical_name(args.cycle) if args.cycle else (scen.cycle if scen else None)
    if cycle is None:
        raise CliError("give --cycle NAME (with --from/--to) or --scenario NAME")
    get_cycle(cycle)
    t_from = args.t_from if args.t_from is not None else (scen.t_from if scen else 0.0)
    t_to = args.t_to if args.t_to is not None else (scen.t_to if scen else None)
    if t_to is None:
        raise CliError("--to S: the segment's end (s)")
    if args.init:
        try:
            init = tuple(float(x) for x in args.init.split(","))
        except ValueError:
            init = ()
        if len(init) != 5:
            raise CliError(f"--init {args.init}: expected Tf_stat,Tr_stat,T_cool,Tf_rot,Tr_rot in °C")
    elif scen:
        init = scen.init
    else:
        init = (60.0,) * 5 if args.hold_temperatures else (25.0,) * 5
    if any(not -40.0 <= x <= 200.0 for x in init):
        raise CliError(f"--init: temperatures must lie in -40..200 °C, got {','.join(f'{x:g}' for x in init)}")
    params = load_params(args.params)
    cal = load_calibration(args.ecu_calibration, args.motor_map)
    o = cal.ecu.observer
    regen = args.recuperation or ("rear" if args.hold_temperatures else "both")
    try:
        prob = to.build_problem(cycle, t_from, t_to, init, args.ambient, params,
                                (o.alpha_per_s, o.beta_c_per_ws, o.gamma_per_s, o.delta_per_s),
                                hold=args.hold_temperatures, u_max=0.5 if args.hold_temperatures else 1.0,
                                both_regen=regen == "both", declutch=args.declutch)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    res = opt.optimize(prob, cal.motor_map, args.u0, dp=args.dp, multistart=args.multistart, scenario=scen)
    out = args.out or Path("out") / f"optimize_{cycle}_{t_from:g}-{t_to:g}_{datetime.now().strftime('%Y%m%d-%H%M%S')}"
    try:
        files = opt.write(res, out, figures=not args.no_figures)
    except OSError as exc:
        raise CliError(f"cannot write to {out}: {exc.strerror or exc}", 1) from None
    if args.json:
        print_json({**res.summary(), "files": [str(f) for f in files]})
    else:
        print(opt.text(res))
        for f in files:
            print(f"wrote {f}")
    return 0


def cmd_ecu(args: argparse.Namespace) -> int:
    from firmware_py.__main__ import main as ecu_main

    return ecu_main(args.rest, prog="opener ecu")


def cmd_sim(args: argparse.Namespace) -> int:
    from vehicle_sim.node.main import main as sim_main

    return sim_main(args.rest, prog="opener sim")


def cmd_record(args: argparse.Namespace) -> int:
    import signal
    import threading
    import time

    from dbc import bus as busmod

    from vehicle_sim.bench.logs.mcap_log import McapLog, RecordingError

    cfg = busmod.resolve(args)
    bus = busmod.open_bus(cfg, recorder=True)
    try:
        log = McapLog(args.file, metadata={"bus": busmod.describe(cfg), "recorder": "opener record"}, bus=bus)
    except RecordingError as exc:
        bus.shutdown()
        raise CliError(str(exc), 1) from None
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *a: stop.set())
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    print(f"opener record: recording {busmod.describe(cfg)} to {args.file} (Ctrl-C to stop)", file=sys.stderr, flush=True)
    t0 = time.monotonic()
    while not stop.wait(0.2):
        if args.duration is not None and time.monotonic() - t0 >= args.duration:
            break
    log.close()
    bus.shutdown()
    print(f"opener record: {log.frames} frames to {args.file}" + (f"; {log.failed}" if log.failed else ""),
          file=sys.stderr)
    return 1 if log.failed else 0


def cmd_replay(args: argparse.Namespace) -> int:
    import signal
    import threading

    from dbc import bus as busmod

    from vehicle_sim.bench.logs import replay
    from vehicle_sim.bench.logs.mcap_log import LogError

    try:
        if args.realtime:
            cfg = busmod.resolve(args)
            bus = busmod.open_bus(cfg)
            stop = threading.Event()
            signal.signal(signal.SIGINT, lambda *a: stop.set())
            try:
                cmp, info = replay.replay_realtime(args.log, bus, args.speed, stop)
            finally:
                bus.shutdown()
            mode = f"real time x{args.speed:g} on {busmod.describe(cfg)}"
        else:
            cmp, info = replay.replay_lockstep(args.log, args.strategy, args.ecu_calibration, args.motor_map)
            mode = "lock-step, in-process"
    except LogError as exc:
        raise CliError(str(exc), 2) from None
    if info.get("ticks_in_log", 0) == 0:
        raise CliError(f"{args.log}: no lock-step ticks in this log (nothing to replay)", 2)
    print(format_replay(cmp, info, mode))
    if cmp.truncated:
        print(f"opener replay: warning: {args.log} is truncated {cmp.truncated}", file=sys.stderr)
    return 0 if (cmp.ok or args.realtime) else 1


def format_replay(cmp, info, mode):
    from vehicle_sim.bench.logs.replay import format_summary

    return format_summary(cmp, info, mode)


def add_executor_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--executor", choices=["local", "dask"], default="local",
                   help="local worker processes (default) or a Dask cluster")
    p.add_argument("--scheduler", metavar="ADDR",
                   help="with --executor dask: an existing scheduler (tcp://host:8786); without, a LocalCluster")


def cmd_track(args: argparse.Namespace) -> int:
    """Chapter 5's test-track runs: --runs seeded drivers on a course, one MCAP log each."""
    import signal
    import threading

    from dbc import bus as busmod

    from vehicle_sim.bench.rig import session as rig
    from vehicle_sim.bench.rig.track import TRACK_LOG_DIR, TrackRequest, run_track
    from vehicle_sim.driving.courses import get_course, load_course_file

    course = load_course_file(args.course_file) if args.course_file else get_course(args.course)
    if args.runs < 1:
        raise CliError(f"--runs must be >= 1, got {args.runs}")
    cal = resolve_calibration(args)
    strategy = strategy_name(cal, args.strategy)
    args.sync, args.hold_temperatures, args.ambient, args.soc = True, None, args.ambient, args.soc
    resolve_plant(args)
    bus_cfg, note = choose_bus(args)
    if bus_cfg is not None:
        busmod.open_bus(bus_cfg).shutdown()  # one-line error now if it cannot be opened
    cal_args = []
    for flag, val in (("--ecu-calibration", args.ecu_calibration), ("--motor-map", args.motor_map),
                      ("--predictor", getattr(args, "predictor", None))):
        if val:
            cal_args += [flag, str(val)]
    req = TrackRequest(["--course-file", str(args.course_file)] if args.course_file else ["--course", args.course],
                       course.name, strategy, args.runs, args.seed, bus_cfg, args.log_dir or TRACK_LOG_DIR, cal_args,
                       _passthrough_plant(args), args.ack_timeout)
    say = (lambda line: None) if args.json else (lambda line: print(line, flush=True))
    seeds = f"driver seeds {args.seed}-{args.seed + args.runs - 1}" if args.runs > 1 else f"driver seed {args.seed}"
    say(f"opener track: {course.name} ({course.length_m:.0f} m), {strategy}, {args.runs} run{'s' * (args.runs > 1)}, "
        f"{seeds}, lock-step, clutch synchronisation on; {note}")
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *a: stop.set())
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    try:
        reps = run_track(req, stop, say)
    except rig.RigError as exc:
        raise CliError(str(exc), 1) from None
    if args.json:
        print_json([{k: r.get(k) for k in ("run", "driver_seed", "strategy", "duration_s", "distance_km",
                                           "energy_kwh", "switches", "min_dt_s", "course_completed", "log",
                                           "recording_error", "recorder_missed_frames", "topology", "bus")}
                    for r in reps])
    else:
        logs = " ".join(r["log"] for r in reps)
        say(f"analyse with: opener analyze {logs}")
    bad = any(r.get("recording_error") for r in reps)
    return EXIT_RECORDING if bad else (130 if stop.is_set() else 0)


def cmd_analyze(args: argparse.Namespace) -> int:
    """Chapter 5's distance-based analysis of MCAP logs: corridor, exclusion, tables 5.1/5.2, fig. 5.2-5.5."""
    from dbc import load_database
    from dbc.codec import Codec

    from vehicle_sim.bench.studies import track_analysis as ta
    from vehicle_sim.bench.studies.track_report import format_summary, write_outputs

    codec = Codec(load_database(args.dbc))
    signals = dict(ta.SIGNALS)
    for spec in args.signal or []:
        role, ref = ta.parse_signal(spec)
        signals[role] = ref
    if args.label and len(args.label) != len(args.logs):
        raise CliError(f"--label: give one per log ({len(args.logs)}), got {len(args.label)}")
    warn = (lambda m: None) if args.quiet else ta.stderr_warn
    try:
        runs = [ta.read_run(p, codec, signals, args.time, args.label[i] if args.label else None, warn=warn)
                for i, p in enumerate(args.logs)]
        groups = ta.group_by_course(runs)
        results = [ta.analyse(g, args.step, sigma_floor_ms=args.sigma_floor / 3.6, warn=warn) for g in groups.values()]
    except (ta.AnalysisError, ta.LogError) as exc:
        raise CliError(str(exc), 1) from None
    out = args.out or (Path("logs") / "analysis")
    written = []
    try:
        for a in results:
            written += write_outputs(a, out, args.reference, plots=not args.no_plots)
    except OSError as exc:
        raise CliError(f"cannot write to {out}: {exc.strerror or exc}", 1) from None
    if args.json:
        print_json([{"course": a.course, "step_m": a.step_m, "length_m": float(a.s[-1]), "table": a.table(args.reference),
                     "runs": [r.__dict__ for r in a.rows], "notes": a.notes} for a in results])
    else:
        for a in results:
            print(format_summary(a, args.reference))
            print()
        print(f"written: {', '.join(str(p) for p in written)}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = OneLineParser(prog="opener", description="Energy-manager HIL rehearsal rig (dual-motor EV, thesis Pfeifer 2013)")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    p = sub.add_parser("cycles", help="list the shipped driving cycles")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=cmd_cycles)

    p = sub.add_parser("simulate", help="one offline run: the ECU (--strategy) or a reference policy against the plant")
    add_cycle_args(p)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--strategy", metavar="BMx",
                   help="run the real ECU code in-process with this design (BM1-BM20, BM13T, or any in the calibration)")
    g.add_argument("--policy", choices=("fifty", "oracle"), default="fifty",
                   help="bench reference instead of the ECU: fifty = 50:50, oracle = the plant's own optimum")
    add_plant_args(p)
    add_calibration_args(p)
    p.add_argument("--no-reference", action="store_true", help="skip the BM5 reference run (no ΔSOC_imp)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_simulate)

    from dbc.bus import add_bus_args

    p = sub.add_parser("run", help="the main job: ECU + plant + recorder over CAN, one driving cycle, report and MCAP log")
    add_cycle_args(p)
    p.add_argument("--strategy", metavar="BMx", help="ECU design (default: the calibration's active one, BM13)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    add_bus_args(p)
    p.add_argument("--log", type=Path, metavar="FILE", help="MCAP file (default logs/<time>_<cycle>_<strategy>_<mode>.mcap)")
    p.add_argument("--embedded", action="store_true",
                   help="run all three in this process on python-can's virtual bus even where vcan0 exists")
    p.add_argument("--ack-timeout", type=float, default=2.0, metavar="S", help="lock-step acknowledgement timeout")
    p.add_argument("--fault", action="append", metavar="SPEC",
                   help="inject a fault, e.g. drop:VEH_Pedals@10-11, freeze:front_stator_c@5, kill:ecu@20 (repeatable; docs/robustness.md)")
    p.add_argument("--scenario", type=Path, metavar="FILE", help="TOML scenario file of [[fault]] entries")
    p.add_argument("--dbc", type=Path, metavar="FILE",
                   help="communication matrix for both nodes and the recorder (default dbc/opener.dbc)")
    add_plant_args(p)
    add_calibration_args(p)
    p.add_argument("--json", action="store_true", help="print one JSON object (the keys of simulate --json, plus log)")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("study", help="the calibration study of chapter 3: designs x cycles -> appendix-B tables, "
                                     "fig. 3.6-3.10, a report against the thesis")
    p.add_argument("--preset", choices=["chapter3.2", "chapter3.3"],
                   help="chapter3.2 (default): BM1-BM20 on NEDC, FTP-75 and the AVL stand-ins, ideal clutch; "
                        "chapter3.3: synchronisation effects and the predictor (BM2, BM13, PRED2/4/6, PERFECT2/4/6 "
                        "on the four real-life cycles, --sync), tables 3.6-3.8, fig. 3.18/3.19")
    p.add_argument("--cycles", nargs="+", metavar="NAME",
                   help="default: NEDC, FTP-75 and the three stand-ins for the AVL cycles")
    p.add_argument("--strategies", nargs="+", metavar="BMx",
                   help="designs, ranges allowed (default BM1-BM20; BM5 is always run, ΔSOC_imp needs it); "
                        "PRED<N> the predictive designs, PERFECT<N> the perfect-prediction oracle")
    p.add_argument("--sync", dest="sync", action=argparse.BooleanOptionalAction, default=None,
                   help="the front clutch's speed synchronisation (default off: the ideal clutch of §3.2)")
    p.add_argument("--hold-temperatures", metavar="C", type=float, default=60.0,
                   help="motor temperatures held at C °C (default 60, as the thesis)")
    p.add_argument("--thermal", action="store_true", help="run the thermal plant instead of holding temperatures")
    p.add_argument("--ambient", metavar="C", type=float, default=None)
    p.add_argument("--params", metavar="FILE", type=Path, help="plant parameter file")
    add_calibration_args(p)
    p.add_argument("--jobs", type=int, metavar="N", help="parallel runs (default: one per CPU)")
    p.add_argument("--out", type=Path, metavar="DIR", help="output folder (default out/study_<time>)")
    p.add_argument("--duration", type=float, metavar="S", help="drive only the first S seconds of each cycle")
    p.add_argument("--seed", type=int, default=0, help="the driver's pedal-jitter seed (same seed, same numbers)")
    p.add_argument("--alpha", metavar="A:B:STEP", help="sweep threshold hysteresis α over a grid (Nm), with --beta: "
                                                       "a heat map of ΔSOC_imp and switches/s")
    p.add_argument("--beta", metavar="A:B:STEP", help="β grid (Nm), e.g. 0:40:5")
    p.add_argument("--no-held-out", action="store_true",
                   help="predictive designs use the ECU's network on every cycle (default: the one trained without it)")
    add_executor_args(p)
    p.add_argument("--no-figures", action="store_true", help="tables and report only")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--json", action="store_true", help="print the results as one JSON object")
    p.set_defaults(func=cmd_study)

    p = sub.add_parser("optimize", help="temperature optimisation of ch. 4: problem 4.3 on a cycle segment by SQP "
                                        "(and DP), beside the chapter-3 splits")
    p.add_argument("--cycle", metavar="NAME")
    p.add_argument("--from", dest="t_from", type=float, metavar="S", help="segment start [s] (default 0)")
    p.add_argument("--to", dest="t_to", type=float, metavar="S", help="segment end [s]")
    p.add_argument("--scenario", metavar="NAME", help="one of §4.6's four (fig. 4.9-4.12): ftp75, artemis-urban, "
                                                     "artemis-rural, artemis-motorway130 - segment and temperatures")
    p.add_argument("--init", metavar="Tf,Tr,Tc,Tfr,Trr",
                   help="initial T_f,stat, T_r,stat, T_cool and the held rotor temperatures T_f,rot, T_r,rot [°C]")
    p.add_argument("--ambient", type=float, default=25.0, metavar="C", help="ambient temperature (default 25, §4.6)")
    p.add_argument("--hold-temperatures", action="store_true",
                   help="every temperature stays at its initial value and u_f <= 0.5 (the check of §4.5.2)")
    p.add_argument("--recuperation", choices=["both", "rear"],
                   help="which motors recuperate (default: both, §4.6; rear with --hold-temperatures, as ch. 3)")
    p.add_argument("--u0", type=float, default=0.5, help="SQP's initial u_f (thesis: 0.5; fig. 4.8: 0.25)")
    p.add_argument("--declutch", action="store_true",
                   help="u_f = 0 decouples the front motor, as our vehicle does (default: both clutches closed, §4.5.2)")
    p.add_argument("--dp", action="store_true", help="also the global optimum by dynamic programming")
    p.add_argument("--multistart", action="store_true", help="also SQP from several initial guesses, the best kept")
    p.add_argument("--params", metavar="FILE", type=Path, help="plant parameter file")
    add_calibration_args(p)
    p.add_argument("--out", type=Path, metavar="DIR", help="output folder (default out/optimize_<cycle>_<segment>_<time>)")
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_optimize)

    p = sub.add_parser("train-predictor", help="the switch predictor of §3.3 from scratch: data set, "
                                               "leave-one-cycle-out table 3.5, weights for the ECU")
    p.add_argument("--cycles", nargs="+", metavar="NAME", default=["ftp75", "artemis-urban", "artemis-rural",
                                                                   "artemis-motorway130"],
                   help="default: FTP-75 and the stand-ins for the AVL Urban, Extraurban and Highway cycles")
    p.add_argument("--seeds", default="0,1,2,3,4", metavar="S,S,...", help="driver seeds of the data runs")
    p.add_argument("--horizons", default="2,4,6", metavar="N,N,...", help="prediction intervals N [s]")
    p.add_argument("--hidden", type=int, default=20, help="hidden sigmoid units (thesis: 20)")
    p.add_argument("--restarts", type=int, default=5, help="random initialisations per network; the best is kept")
    p.add_argument("--seed", type=int, default=0, help="training seed (same seed, same weights)")
    p.add_argument("--sync", dest="sync", action=argparse.BooleanOptionalAction, default=True,
                   help="data runs with the clutch synchronisation (default on, as §3.3.3)")
    p.add_argument("--params", metavar="FILE", type=Path, help="plant parameter file")
    add_calibration_args(p)
    p.add_argument("--duration", type=float, metavar="S", help="drive only the first S seconds of each cycle")
    p.add_argument("--out", type=Path, metavar="DIR", help="output folder (default out/predictor_<time>)")
    p.add_argument("--weights", type=Path, metavar="FILE",
                   help="where to write the weights (default <out>/predictor.npz; the ECU's: firmware_py/cal/predictor.npz)")
    p.add_argument("--jobs", type=int, metavar="N", help="parallel data runs (default: one per CPU)")
    p.add_argument("--executor", choices=["local", "dask"], default="local")
    p.add_argument("--scheduler", metavar="ADDR")
    p.add_argument("--no-figures", action="store_true")
    p.set_defaults(func=cmd_train_predictor)

    p = sub.add_parser("track", help="test-track runs of chapter 5: seeded drivers on course 1 or 2, lock-step, "
                                     "clutch synchronisation on, one MCAP log per run")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--course", metavar="N", help="1 (fast, radii 54-100 m) or 2 (tight, mountain pass)")
    g.add_argument("--course-file", metavar="FILE", type=Path, help="a course of your own (TOML segments)")
    p.add_argument("--strategy", metavar="BMx", required=True, help="ECU design (the thesis: BM5, BM2, BM13)")
    p.add_argument("--runs", type=int, default=3, metavar="N", help="runs (default 3, as the thesis)")
    p.add_argument("--seed", type=int, default=1, metavar="S",
                   help="driver seed of the first run; run i gets S+i-1 (same seed, same drivers for every strategy)")
    add_bus_args(p)
    p.add_argument("--embedded", action="store_true", help="all in this process on python-can's virtual bus")
    p.add_argument("--log-dir", type=Path, metavar="DIR", help="where the logs go (default logs/track)")
    p.add_argument("--ack-timeout", type=float, default=2.0, metavar="S", help="lock-step acknowledgement timeout")
    p.add_argument("--params", metavar="FILE", type=Path, help="plant parameter file")
    p.add_argument("--ambient", metavar="C", type=float, default=None, help="ambient temperature")
    p.add_argument("--soc", metavar="X", type=float, default=None, help="initial state of charge, 0-1")
    add_calibration_args(p)
    p.add_argument("--json", action="store_true", help="print one JSON list (a record per run)")
    p.set_defaults(func=cmd_track)

    p = sub.add_parser("analyze", help="distance-based analysis of MCAP logs (ch. 5): ±2σ corridor, exclusion, "
                                       "tables 5.1/5.2, fig. 5.2-5.5")
    p.add_argument("logs", nargs="+", type=Path, metavar="LOG", help="MCAP logs (any recorder's, with the signals)")
    p.add_argument("--step", type=float, default=0.5, metavar="M", help="distance step D_d (default 0.5 m, §5.1)")
    p.add_argument("--dbc", type=Path, metavar="FILE", help="DBC to decode the frames (default dbc/opener.dbc)")
    p.add_argument("--signal", action="append", metavar="ROLE=MSG.SIG",
                   help="where a signal is (roles speed, voltage, current, u_f; default "
                        "VEH_Dynamics.vehicle_speed_kmh, BMS_Status.battery_voltage_v, BMS_Status.battery_current_a, "
                        "EM_Status.u_f)")
    p.add_argument("--label", action="append", metavar="NAME",
                   help="strategy of each log, in order (default: the log's metadata, else its file name)")
    p.add_argument("--reference", default="BM5", metavar="NAME", help="the strategy improvements are against (BM5)")
    p.add_argument("--time", choices=("auto", "sim", "log"), default="auto",
                   help="time base: sim = lock-step ticks x 10 ms, log = the recorder's time; auto: sim where the "
                        "log has ticks")
    p.add_argument("--sigma-floor", type=float, default=0.0, metavar="KMH",
                   help="lower bound on σ (km/h) where runs are nearly identical (default 0, the thesis)")
    p.add_argument("--out", type=Path, metavar="DIR", help="tables, CSV, JSON and plots (default logs/analysis)")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--quiet", action="store_true", help="no warnings on stderr")
    p.add_argument("--json", action="store_true", help="print one JSON list (a record per course)")
    p.set_defaults(func=cmd_analyze)

    p = sub.add_parser("ecu", help="the energy-manager process (same as python -m firmware_py)", add_help=False)
    p.add_argument("rest", nargs=argparse.REMAINDER)
    p.set_defaults(func=cmd_ecu)
    p = sub.add_parser("sim", help="the vehicle-simulator process (same as python -m vehicle_sim)", add_help=False)
    p.add_argument("rest", nargs=argparse.REMAINDER)
    p.set_defaults(func=cmd_sim)

    p = sub.add_parser("replay", help="replay a recorded log's plant frames into the ECU and compare its outputs")
    p.add_argument("log", type=Path, metavar="LOG")
    p.add_argument("--realtime", action="store_true", help="send the frames over a bus at their recorded times")
    p.add_argument("--speed", type=float, default=1.0, help="real time: speed factor (2 = twice as fast)")
    p.add_argument("--strategy", metavar="BMx", help="ECU design (default: the one recorded in the log)")
    add_calibration_args(p)
    add_bus_args(p)
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("record", help="record any bus to an MCAP file until Ctrl-C")
    add_bus_args(p)
    p.add_argument("file", type=Path, metavar="FILE")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.set_defaults(func=cmd_record)
    return ap


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("ecu", "sim"):
        # The process commands take their own full option set: hand it over untouched.
        if argv[0] == "ecu":
            from firmware_py.__main__ import main as ecu_main

            return ecu_main(argv[1:], prog="opener ecu")
        from vehicle_sim.node.main import main as sim_main

        return sim_main(argv[1:], prog="opener sim")
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (CliError, CycleError, CourseError, ParameterError, CalibrationError, BusError, DbcError, RecordingError, FaultError,
            ExecutorError) as exc:
        print(f"opener {args.command}: error: {exc}", file=sys.stderr)
        return getattr(exc, "code", EXIT_USAGE)
    except KeyboardInterrupt:
        print(f"opener {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
