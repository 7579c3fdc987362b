"""Every numeric option of every program, and every fault parameter, is refused at start when it is
NaN, infinite, negative, zero or huge where that makes no sense: one line on stderr, exit 2
(dbc.common.cli's option types, dbc/bus/faults.py's PARAMS). All in this process (vehicle_sim.commands.main),
so nothing is started: a refused value never gets past argparse or the fault parser.
"""

from __future__ import annotations

import functools
import math
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import firmware_py.__main__ as ecu_main
import vehicle_sim.commands as commands
import vehicle_sim.node.main as sim_main
from dbc.bus.faults import KINDS, MAX_FAULTS, PARAMS, Fault, FaultError, faults_from_args, load_scenario, parse_fault
from dbc.codec import default_codec
from vehicle_sim.commands import build_parser, main

CODEC = default_codec()


@pytest.fixture(autouse=True, scope="module")
def _parsers_built_once():
    """main() builds its parser (~30 ms, all twelve commands) on every call; the ~700 calls here reuse one."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(commands, "build_parser", functools.lru_cache(None)(commands.build_parser))
        mp.setattr(ecu_main, "build_parser", functools.lru_cache(None)(ecu_main.build_parser))
        mp.setattr(sim_main, "build_parser", functools.lru_cache(None)(sim_main.build_parser))
        yield
DAY = 86400.0
SEED_MAX = 2**32 - 1

# What each program needs besides the option under test, so that only that option can be wrong.
PREFIX = {
    "simulate": ["simulate", "--cycle", "nedc"],
    "run": ["run", "--cycle", "nedc"],
    "study": ["study"],
    "optimize": ["optimize", "--cycle", "nedc", "--to", "50"],
    "train-predictor": ["train-predictor"],
    "track": ["track", "--course", "1", "--strategy", "BM5"],
    "analyze": ["analyze", "x.mcap"],
    "replay": ["replay", "x.mcap"],
    "record": ["record", "x.mcap"],
    "ecu": ["ecu"],
    "sim": ["sim", "--cycle", "nedc"],
}

# (program, option, kind, low, high, low open?) - the documented bounds (docs/robustness.md)
F, I = "float", "int"
OPTIONS = [
    *[(c, "--duration", F, 0.0, DAY, True) for c in ("simulate", "run", "study", "train-predictor", "record", "ecu", "sim")],
    *[(c, "--driver-seed", I, 0, SEED_MAX, False) for c in ("simulate", "run", "sim")],
    *[(c, "--hold-temperatures", F, -40.0, 200.0, False) for c in ("simulate", "run", "study", "sim")],
    *[(c, "--ambient", F, -40.0, 60.0, False) for c in ("simulate", "run", "study", "optimize", "track", "sim")],
    *[(c, "--soc", F, 0.0, 1.0, True) for c in ("simulate", "run", "track", "sim")],
    *[(c, "--ack-timeout", F, 0.01, 60.0, False) for c in ("run", "track", "sim")],
    *[(c, "--bitrate", I, 1, 1_000_000, False) for c in ("run", "track", "replay", "record", "ecu", "sim")],
    *[(c, "--jobs", I, 1, 256, False) for c in ("study", "train-predictor")],
    *[(c, "--seed", I, 0, SEED_MAX, False) for c in ("study", "train-predictor", "track")],
    ("study", "--to-torque", F, 0.0, 10.0, True),
    ("study", "--sync-power", F, 0.0, 50000.0, False),
    ("optimize", "--from", F, 0.0, DAY, False),
    ("optimize", "--to", F, 0.0, DAY, False),
    ("optimize", "--u0", F, 0.0, 1.0, False),
    ("train-predictor", "--hidden", I, 1, 1000, False),
    ("train-predictor", "--restarts", I, 1, 100, False),
    ("track", "--runs", I, 1, 100, False),
    ("analyze", "--step", F, 0.01, 100.0, False),
    ("analyze", "--sigma-floor", F, 0.0, 100.0, False),
    ("replay", "--speed", F, 0.01, 1000.0, False),
    ("ecu", "--idle-timeout", F, 0.0, DAY, True),
    ("sim", "--hello-timeout", F, 0.0, 3600.0, True),
]
ALWAYS_BAD = ["nan", "NaN", "inf", "-inf", "1e999", "1e9", "-1e9", "abc", "", "0x10"]


def _bad_values(kind, lo, hi, lo_open) -> list[str]:
    out = list(ALWAYS_BAD)
    out += [repr(lo)] if lo_open else [repr(lo - 1 if kind == I else lo - 0.001 - abs(lo) * 1e-6)]
    out += [repr(hi + 1 if kind == I else hi * 1.001 + 0.001)]
    if kind == I:
        out += ["1.5", "99999999999999999999999"]
    return out


CASES = [(prog, opt, v) for prog, opt, kind, lo, hi, lo_open in OPTIONS for v in _bad_values(kind, lo, hi, lo_open)]
LISTS = [
    ("train-predictor", "--seeds", ["1,nan", "-1", "1,2.5", "4294967296", ",", "1," * 30, "inf"]),
    ("train-predictor", "--horizons", ["nan", "0", "1,inf", "61", "-2", "1," * 30, "x"]),
    ("study", "--alpha", ["nan:1:1", "0:inf:1", "0:40:0", "0:40:-5", "0:1000:0.001", "0:40:1e-300", "1e9", "-1",
                          "nan", "inf", "1," * 60]),
    ("study", "--beta", ["nan", "0:nan:5", "40:0:5", "5,-1"]),
    ("optimize", "--init", ["1,2,nan,4,5", "1,2,3,4,inf", "1,2,3,4,5,6", "300,1,1,1,1", "a,b,c,d,e"]),
]
CASES += [(prog, opt, v) for prog, opt, values in LISTS for v in values]


def _main(argv, capsys):
    t0 = time.monotonic()
    try:
        rc = main(argv)
    except SystemExit as exc:
        rc = exc.code
    return rc, capsys.readouterr().err, time.monotonic() - t0


def _one_line(err: str, *fragments: str) -> str:
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    for f in fragments:
        assert f in lines[0], lines[0]
    return lines[0]


@pytest.mark.parametrize("prog, opt, value", CASES, ids=[f"{p} {o}={v[:20]}" for p, o, v in CASES])
def test_a_bad_numeric_option_is_refused_in_one_line(capsys, prog, opt, value):
    rc, err, dt = _main([*PREFIX[prog], f"{opt}={value}"], capsys)
    assert rc == 2, (rc, err)
    assert dt < 5
    _one_line(err, opt.lstrip("-"))


def test_the_message_says_the_range(capsys):
    _, err, _ = _main(["simulate", "--cycle", "nedc", "--duration", "nan"], capsys)
    assert _one_line(err).startswith("opener simulate: error: --duration must be > 0 and at most 86400 s, got 'nan'")
    _, err, _ = _main(["replay", "x.mcap", "--speed", "0"], capsys)
    _one_line(err, "--speed must be a finite number in [0.01, 1000], got '0'")
    _, err, _ = _main(["track", "--course", "1", "--strategy", "BM5", "--runs", "1000000000"], capsys)
    _one_line(err, "--runs must be a whole number in 1..100")
    _, err, _ = _main(["ecu", "--idle-timeout", "-1"], capsys)
    _one_line(err, "opener ecu: error: --idle-timeout must be > 0")


def test_track_seed_plus_runs_stays_a_seed(capsys):
    rc, err, _ = _main(["track", "--course", "1", "--strategy", "BM5", "--seed", str(SEED_MAX), "--runs", "3"], capsys)
    assert rc == 2
    _one_line(err, "the last run's seed")


def _parse(prog, opt, text):
    """The option's value as the program's parser reads it (SystemExit 2 when refused); nothing runs."""
    argv = [*PREFIX[prog][1:], f"{opt}={text}"]
    if prog in ("ecu", "sim"):
        return vars((ecu_main if prog == "ecu" else sim_main).build_parser().parse_args(argv))
    return vars(commands.build_parser().parse_args([PREFIX[prog][0], *argv]))


_numbers = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr),
                     st.integers(-2**70, 2**70).map(str),
                     st.floats(-1e6, 1e6).map(lambda x: f"{x:.3f}"),
                     st.sampled_from(["nan", "inf", "-0", "1e-320", " 5", "5 ", "+5", "1_000"]))


@settings(max_examples=300, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(st.sampled_from(OPTIONS), _numbers)
def test_any_number_parses_within_its_bounds_or_is_refused(capsys, option, text):
    prog, opt, kind, lo, hi, lo_open = option
    try:
        ns = _parse(prog, opt, text)
    except SystemExit as exc:
        assert exc.code == 2
        _one_line(capsys.readouterr().err, opt.lstrip("-"))
        return
    v = ns[{"--from": "t_from", "--to": "t_to"}.get(opt, opt.lstrip("-").replace("-", "_"))]
    if isinstance(v, list):  # an option of several values (nargs="+") read from one
        (v,) = v
    assert isinstance(v, int if kind == I else float) and math.isfinite(v)
    assert (v > lo if lo_open else v >= lo) and v <= hi, (opt, text, v)


def test_valid_values_still_parse():
    assert _parse("simulate", "--duration", "30")["duration"] == 30.0
    assert _parse("run", "--ack-timeout", "2")["ack_timeout"] == 2.0
    assert _parse("study", "--alpha", "0:40:10")["alpha"] == (0.0, 10.0, 20.0, 30.0, 40.0)
    assert _parse("train-predictor", "--horizons", "2,4,6")["horizons"] == [2.0, 4.0, 6.0]
    assert build_parser().parse_args(["train-predictor"]).seeds == [0, 1, 2, 3, 4]  # the default, through its type
    assert _parse("ecu", "--bitrate", "500000")["bitrate"] == 500000
    assert _parse("sim", "--hello-timeout", "30")["hello_timeout"] == 30.0


# -- fault specs: every parameter of every kind -------------------------------------------------------
TARGET = {"drop": "VEH_Pedals", "delay": "VEH_Pedals", "duplicate": "VEH_Pedals", "corrupt": "ESP_Brake",
          "badcrc": "INV_R_Status", "stale": "BMS_Status", "freeze": "front_stator_c", "jump": "rear_stator_c",
          "nan": "battery_voltage_v", "kill": "ecu", "silence": "plant", "busdown": "", "txfull": "ecu", "noise": "",
          "spoof": "EM_TorqueCmd", "replay": "EM_TorqueCmd", "forge-stop": "", "copy": "SIM_FvSync"}
assert set(TARGET) == set(KINDS)
PARAM_BAD = {"ms": ["0", "-5"], "fail": ["0", "2.5", "-1", "1001"], "rate": ["0", "-1", "10001"],
             "seed": ["-1", "1.5", "4294967296"], "delta": ["1000001", "-1e7"], "value": ["1e7", "-1000001"],
             "per_tick": ["0", "1.5", "-1", "1e6"], "times": ["0", "1.5", "-1", "11"]}


def _spec(kind: str, when: str = "@1-2", extra: str = "") -> str:
    t = TARGET[kind]
    return f"{kind}{':' + t if t else ''}{when}{extra}"


PARAM_CASES = [(kind, key, v) for kind, keys in PARAMS.items() for key in keys
               for v in ["nan", "inf", "-inf", "1e10", "-1e9", "1e999", *PARAM_BAD[key]]]


@pytest.mark.parametrize("kind, key, value", PARAM_CASES)
def test_every_fault_parameter_is_bounded(kind, key, value):
    with pytest.raises(FaultError) as exc:
        parse_fault(_spec(kind, extra=f",{key}={value}"), CODEC)
    msg = str(exc.value)
    assert "\n" not in msg and f"{key}=" in msg and "out of range" in msg, msg


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("when, says", [
    ("@nan", "the start nan s"), ("@inf", "the start inf s"), ("@1e9", "the start 1e+09 s"), ("@-1", "start must be"),
    ("@5-2", "not after the start"), ("@5-5", "not after the start"), ("@5-nan", "the end nan s"),
    ("@5-1e9", "the end 1e+09 s"), ("@86401", "0..86400"),
])
def test_fault_times_are_bounded(kind, when, says):
    with pytest.raises(FaultError, match=says.replace("+", r"\+")) as exc:
        parse_fault(_spec(kind, when), CODEC)
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize("kind", KINDS)
def test_a_parameter_a_kind_does_not_take_is_refused(kind):
    with pytest.raises(FaultError, match=f"{kind} has no parameter 'foo'"):
        parse_fault(_spec(kind, extra=",foo=1"), CODEC)


@pytest.mark.parametrize("spec, says", [
    ("drop:NO_SUCH@1", "no message 'NO_SUCH'"), ("freeze:no_signal@1", "no signal 'no_signal'"),
    ("jump:e2e_counter@1,delta=1", "use badcrc or stale"), ("nan:e2e_crc@1", "use badcrc or stale"),
    ("kill:vehicle@1", "needs a node"), ("noise:plant@1", "takes no target"),
    ("drop:VEH_Pedals\n@1,ms=1", "drop has no parameter 'ms'"),
])
def test_fault_targets_must_exist(spec, says):
    with pytest.raises(FaultError, match=says) as exc:
        parse_fault(spec, CODEC)
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize("spec", ["noise@5,rate=1e9", "txfull:ecu@1,fail=inf", "jump:rear_stator_c@1,delta=inf",
                                  "delay:VEH_Pedals@1,ms=nan", "drop:VEH_Pedals@nan", "kill:ecu@20-10",
                                  "freeze:front_stator_c@1,value=1e999", "noise@1,seed=-1", "drop:VEH_Nothing@1"])
def test_opener_run_refuses_the_fault_at_start(tmp_path, capsys, spec):
    log = tmp_path / "x.mcap"
    rc, err, dt = _main(["run", "--cycle", "nedc", "--duration", "1", "--embedded", "--log", str(log), "--fault", spec],
                        capsys)
    assert rc == 2 and dt < 10, (rc, err)
    _one_line(err, "opener run: error: fault '")
    assert not log.exists()


def test_the_processes_refuse_a_bad_fault_too(capsys):
    for argv, says in ((["ecu", "--fault", "noise@1,rate=inf", "-i", "virtual", "-c", "h13o"], "ecu: error:"),
                       (["sim", "--cycle", "nedc", "--fault", "txfull:plant@1,fail=nan", "-i", "virtual", "-c", "h13o"],
                        "sim: error:")):
        rc, err, _ = _main(argv, capsys)
        assert rc == 2, err
        _one_line(err, says, "out of range")


@pytest.mark.parametrize("body, says", [
    ("kind = 'noise'\nrate = inf", "rate=inf is out of range"),
    ("kind = 'noise'\nrate = nan", "rate=nan is out of range"),
    ("kind = 'drop'\ntarget = 'VEH_Pedals'\nstart_s = nan", "the start nan s"),
    ("kind = 'drop'\ntarget = 'VEH_Pedals'\nstart_s = -5.0", "the start -5 s"),
    ("kind = 'drop'\ntarget = 'VEH_Pedals'\nstart_s = 5\nend_s = -inf", "end_s is not after start_s"),
    ("kind = 'drop'\ntarget = 'VEH_Pedals'\nstart_s = 5\nend_s = 1e9", "the end 1e+09 s"),
    ("kind = 'txfull'\ntarget = 'ecu'\nfail = 1e9", "fail=1e+09 is out of range"),
    ("kind = 'txfull'\ntarget = 'ecu'\nfail = true", "fail must be a number"),
    ("kind = 'jump'\ntarget = 'rear_stator_c'\ndelta = -inf", "delta=-inf"),
    ("kind = 'drop'\ntarget = 5", "target must be a name"),
    ("kind = 'drop'\ntarget = 'VEH_Pedals'\nwhen = 3", "drop has no parameter 'when'"),
    ("kind = 'freeze'\ntarget = \"a\\nb\"", "no signal 'a\\nb'"),
])
def test_scenario_entries_are_bounded_alike(tmp_path, body, says):
    p = tmp_path / "s.toml"
    p.write_text("[[fault]]\n" + body + "\n")
    with pytest.raises(FaultError) as exc:
        load_scenario(p, CODEC)
    msg = str(exc.value)
    assert "\n" not in msg and says in msg and str(p) in msg, msg


def test_at_most_max_faults(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text("[[fault]]\nkind = 'busdown'\n" * (MAX_FAULTS + 1))
    with pytest.raises(FaultError, match=f"more than {MAX_FAULTS}"):
        load_scenario(p, CODEC)
    with pytest.raises(FaultError, match=f"more than {MAX_FAULTS}"):
        faults_from_args(["busdown@1"] * (MAX_FAULTS + 1), None, CODEC)
    ok = tmp_path / "ok.toml"
    ok.write_text("[[fault]]\nkind = 'busdown'\n" * 2)
    with pytest.raises(FaultError, match=f"{MAX_FAULTS + 1} faults"):
        faults_from_args(["busdown@1"] * (MAX_FAULTS - 1), ok, CODEC)


def test_valid_specs_still_parse():
    assert parse_fault("noise@5,rate=100,seed=3", CODEC).params == {"rate": 100.0, "seed": 3.0}
    assert parse_fault("txfull:ecu@15-16,fail=2", CODEC).end_s == 16.0
    assert parse_fault("jump:torque_cmd_rear_nm@15-16,delta=300", CODEC).params == {"delta": 300.0}
    assert parse_fault("drop:VEH_Pedals@5-inf", CODEC) == Fault("drop", "VEH_Pedals", 5.0, math.inf, {})


# -- hypothesis: specs with valid structure and hostile contents --------------------------------------
_fnum = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr), st.integers(-10**12, 10**12).map(str),
                  st.sampled_from(["", "x", "1e999", "-0", "86400", "86400.0001", "10000", "1000", "0"]))
_keys = st.sampled_from(["ms", "fail", "rate", "seed", "delta", "value", "foo", ""])
_targets = st.sampled_from(["VEH_Pedals", "EM_TorqueCmd", "front_stator_c", "tick", "e2e_crc", "ecu", "plant", "",
                            "NOPE", "bus"])


@st.composite
def specs(draw):
    kind = draw(st.sampled_from([*KINDS, "DROP", "melt"]))
    target = draw(_targets)
    when = "" if draw(st.booleans()) else "@" + draw(_fnum) + ("" if draw(st.booleans()) else "-" + draw(_fnum))
    params = "".join(f",{draw(_keys)}={draw(_fnum)}" for _ in range(draw(st.integers(0, 3))))
    return f"{kind}{':' + target if target else ''}{when}{params}"


@settings(max_examples=300, deadline=None, derandomize=True)
@given(specs())
def test_a_fault_spec_parses_within_its_bounds_or_is_refused(spec):
    try:
        f = parse_fault(spec, CODEC)
    except FaultError as exc:
        assert "\n" not in str(exc)
        return
    assert 0 <= f.start_s < f.end_s and f.start_s <= DAY and (f.end_s <= DAY or f.end_s == math.inf)
    for key, v in f.params.items():
        lo, hi, integer, _ = PARAMS[f.kind][key]
        assert math.isfinite(v) and lo <= v <= hi and (not integer or float(v).is_integer()), (spec, key, v)


# -- analyze --signal ROLE=Message.signal ---------------------------------------------------
_signal_specs = st.one_of(
    st.text(max_size=60),
    st.builds(lambda r, m, s: f"{r}={m}.{s}", st.sampled_from(["speed", "voltage", "current", "u_f", "x", ""]),
              st.text(max_size=20), st.text(max_size=20)),
    st.sampled_from(["speed=VEH_Dynamics.vehicle_speed_kmh", "speed=VEH_Dynamics.no_such", "speed=A\nB.c",
                     "u_f=EM_Status.u_f", "speed=" + "M" * 5000 + ".s"]))


@settings(max_examples=300, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(_signal_specs)
def test_any_signal_spec_is_taken_or_refused_in_one_line(opener, tmp_path, spec):
    # before any log is read: the spec and the DBC are checked first, so a log that is not
    # there is the only thing a valid spec can trip over next (one line, exit 2 either way)
    p = opener("analyze", str(tmp_path / "none.mcap"), "--signal", spec, "--no-plots", "--out", str(tmp_path / "o"))
    lines = [x for x in p.stderr.splitlines() if x.strip()]
    assert p.returncode == 2 and len(lines) == 1 and "Traceback" not in p.stderr, (spec, p.stderr[-500:])
    assert len(lines[0]) < 600, lines[0][:200]
    assert not (tmp_path / "o").exists()
