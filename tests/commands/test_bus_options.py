"""python-can's own bus options (can.cli) on every command with a bus, and the virtual-bus rule.

What the options say must reach the bus actually opened: here that is read off the opened
buses (their attributes, their protocol) and off what each process says it opened (the
log's metadata, the ECU's and the plant's own lines), never off the parsed options alone.
python-can's ``virtual`` interface reaches only the buses of one process: a command that
would wait on it for another process is refused in one line.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import can
import pytest
from can.interfaces import virtual

from dbc.bus.options import add_bus_args, bus_argv, configured
from dbc.common.cli import OneLineParser
from tests.netns import netns_ok
from vehicle_sim.bench.logs.mcap_reader import iter_messages, read_metadata

BUS_COMMANDS = {"run": ["run", "--cycle", "nedc"], "track": ["track", "--course", "1", "--strategy", "BM5"],
                "replay": ["replay", "x.mcap"], "record": ["record", "x.mcap"], "ecu": ["ecu"],
                "sim": ["sim", "--cycle", "nedc"]}
ALL_OPTIONS = ["-i", "udp_multicast", "-c", "239.1.2.3", "-b", "500000", "--fd", "--data-bitrate", "2000000",
               "--timing", "f_clock=8000000", "brp=1", "tseg1=5", "tseg2=2", "sjw=1", "nof_samples=1",
               "--filter", "100:7FC", "--bus-kwargs", "port=43001", "hop_limit=2"]


def _channel(tag: str) -> str:
    return f"opts-{tag}-{os.getpid()}-{time.monotonic_ns()}"


@pytest.fixture
def opened(monkeypatch):
    """Every python-can virtual bus opened meanwhile (the bus objects themselves)."""
    seen: list[can.BusABC] = []
    init = virtual.VirtualBus.__init__

    def spy(self, *a, **kw):
        init(self, *a, **kw)
        seen.append(self)

    monkeypatch.setattr(virtual.VirtualBus, "__init__", spy)
    return seen


@pytest.fixture
def no_can_config(monkeypatch, tmp_path):
    """python-can's config sources emptied: HOME a fresh directory, no CAN_* variables."""
    for k in [k for k in os.environ if k.startswith("CAN_")]:
        monkeypatch.delenv(k)
    home = tmp_path / "home"
    home.mkdir()
    monkeypatch.setenv("HOME", str(home))
    return home


@pytest.mark.parametrize("command", sorted(BUS_COMMANDS))
def test_every_command_with_a_bus_takes_python_cans_options(command):
    import firmware_py.__main__ as ecu_main
    import vehicle_sim.node.main as sim_main
    from vehicle_sim.commands import build_parser

    argv = [*BUS_COMMANDS[command], *ALL_OPTIONS]
    own = {"ecu": ecu_main, "sim": sim_main}.get(command)  # the process programs: opener ecu/sim hand them argv
    ns = own.build_parser().parse_args(argv[1:]) if own else build_parser().parse_args(argv)
    cfg = configured(ns)
    assert cfg["fd"] is True and cfg["data_bitrate"] == 2_000_000 and cfg["bitrate"] == 500_000
    assert cfg["port"] == 43001 and cfg["hop_limit"] == 2 and cfg["can_filters"] == [{"can_id": 0x100, "can_mask": 0x7FC}]
    assert isinstance(cfg["timing"], can.BitTiming)
    # what a child process is handed reads back as the same bus
    p = OneLineParser(prog="child")
    add_bus_args(p)
    assert configured(p.parse_args(bus_argv(cfg))) == cfg


def test_filter_and_timing_print_nothing_and_a_bad_one_is_one_line(capsys, opener, one_line_error):
    from vehicle_sim.commands import build_parser

    build_parser().parse_args(["record", "x.mcap", *ALL_OPTIONS])
    assert capsys.readouterr().out == ""  # python-can's actions print what they parsed: not into a --json stdout
    for bad, says in ((["--filter", "zz:1"], "--filter"), (["--timing", "f_clock=1"], "--timing"),
                      (["-b", "0"], "bitrate"), (["-b", "2000000"], "bitrate"), (["--data-bitrate", "-5"], "data-bitrate"),
                      (["--bus-kwargs", "no equals"], "--bus-kwargs"), (["-i", "nope"], "nope")):
        p = opener("record", "x.mcap", *bad)
        one_line_error(p, says)
        assert p.returncode == 2


def test_the_embedded_rig_opens_the_named_virtual_bus_with_fd_filters_and_kwargs(tmp_path, opener, opened, no_can_config):
    ch, log = _channel("emb"), tmp_path / "emb.mcap"
    p = opener("run", "--cycle", "nedc", "--duration", "2", "-i", "virtual", "-c", ch, "--fd", "--filter", "0:0",
               "--bus-kwargs", "rx_queue_size=5000", "preserve_timestamps=True", "--log", log, "--json")
    assert p.returncode == 0, p.stderr
    rep = json.loads(p.stdout)  # one JSON object: nothing python-can printed at parse time
    assert rep["topology"] == "embedded" and rep["recorded_frames"] > 0
    # the opening check, then ECU, plant and recorder: all on the channel named, none on one of its own
    assert len(opened) >= 3 and {b.channel_id for b in opened} == {ch}
    for b in opened:
        assert b.protocol == can.CanProtocol.CAN_FD and b.preserve_timestamps is True and b.queue.maxsize == 5000
        assert b.filters == [{"can_id": 0, "can_mask": 0}]
    shown = f"virtual:{ch} (CAN FD, 1 filter, rx_queue_size=5000, preserve_timestamps=True)"
    assert read_metadata(log)["bus"] == shown and rep["bus"] == shown


def test_python_cans_config_applies_under_the_command_line(tmp_path, opener, opened, no_can_config, monkeypatch):
    (no_can_config / ".canrc").write_text("[default]\ninterface = virtual\nchannel = from-canrc\nrx_queue_size = 4321\n")
    monkeypatch.setenv("CAN_CONFIG", json.dumps({"preserve_timestamps": True}))
    log = tmp_path / "canrc.mcap"
    p = opener("run", "--cycle", "nedc", "--duration", "1", "--log", log)  # nothing named here: ~/.canrc's bus
    assert p.returncode == 0, p.stderr
    assert "in this process on virtual:from-canrc" in p.stdout
    assert len(opened) >= 3 and {b.channel_id for b in opened} == {"from-canrc"}
    assert all(b.queue.maxsize == 4321 and b.preserve_timestamps is True for b in opened)
    opened.clear()
    ch = _channel("over")
    p = opener("run", "--cycle", "nedc", "--duration", "1", "-c", ch, "--log", log, "--overwrite")
    assert p.returncode == 0, p.stderr
    assert len(opened) >= 3 and {b.channel_id for b in opened} == {ch}  # the command line's channel, the file's rest
    assert all(b.queue.maxsize == 4321 and b.preserve_timestamps is True for b in opened)
    shown = read_metadata(log)["bus"]
    assert shown.startswith(f"virtual:{ch} (") and "rx_queue_size=4321" in shown and "preserve_timestamps=True" in shown


@pytest.mark.skipif(not netns_ok(), reason="needs root to make a private network namespace")
def test_the_two_process_rig_hands_the_whole_bus_to_its_children(tmp_path, root):
    """--fd and --bus-kwargs reach the ECU and the plant processes: each says what it opened. The
    ~/.canrc they all read says fd = False, so a child that was not handed --fd opens classic CAN;
    one not handed port= listens on python-can's default port, where the recorder hears nothing."""
    pytest.importorskip("msgpack")
    home = tmp_path / "home"
    home.mkdir()
    (home / ".canrc").write_text("[default]\nfd = False\n")
    log = tmp_path / "udp.mcap"
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")} | {"HOME": str(home)}
    script = ("ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo && "
              f"{sys.executable} -m vehicle_sim.commands run --no-reference --cycle nedc --duration 2 -i udp_multicast "
              f"-c 239.74.163.9 --fd --bus-kwargs port=43219 --log {log} --json")
    p = subprocess.run(["unshare", "-n", "sh", "-c", script], capture_output=True, text=True, timeout=300, cwd=root, env=env)
    assert p.returncode == 0, p.stderr
    rep = json.loads(p.stdout)
    shown = "udp_multicast:239.74.163.9 (CAN FD, port=43219)"
    assert rep["topology"] == "two processes" and rep["bus"] == shown  # the plant process's bus
    assert read_metadata(log)["bus"] == shown                            # the recorder's
    said = [json.loads(d)["message"] for t, _, d in iter_messages(log, {"/rig/events"}) if t == "/rig/events"]
    assert any(s.startswith(f"ecu: BM13 on {shown},") for s in said), said   # the ECU process's
    assert any(s.startswith(f"sim: nedc (2 s) on {shown},") for s in said), said
    assert rep["recorded_frames"] == rep["plant_tx_frames"] + rep["ecu_tx_frames"] > 0


# -- the virtual-bus rule: one process only ------------------------------------------------------------
VIRTUAL_REACH = "reaches only within one process"


def test_run_on_a_named_virtual_bus_is_the_embedded_rig(opener, opened, tmp_path):
    ch = _channel("run")
    p = opener("run", "--cycle", "nedc", "--duration", "1", "-i", "virtual", "-c", ch, "--log", tmp_path / "r.mcap")
    assert p.returncode == 0, p.stderr
    assert f"in this process on virtual:{ch}" in p.stdout and "two processes" not in p.stdout
    assert {b.channel_id for b in opened} == {ch}


def test_record_alone_on_a_virtual_bus_is_refused(opener, one_line_error, tmp_path):
    f = tmp_path / "never.mcap"
    p = opener("record", "-i", "virtual", "-c", _channel("rec"), f, "--duration", "1")
    one_line_error(p, VIRTUAL_REACH, "0 frames", "udp_multicast", "opener run --log")
    assert p.returncode == 2 and not f.exists()


def test_a_realtime_replay_alone_on_a_virtual_bus_is_refused(opener, one_line_error, golden):
    p = opener("replay", golden, "--realtime", "-i", "virtual", "-c", _channel("rep"))
    one_line_error(p, VIRTUAL_REACH, "no ECU", "lock-step")
    assert p.returncode == 2 and "MISMATCH" not in p.stdout


@pytest.mark.parametrize("argv", [["ecu"], ["sim", "--cycle", "nedc"]], ids=["ecu", "sim"])
def test_a_lockstep_node_alone_on_a_virtual_bus_is_refused(opener, one_line_error, argv):
    t = time.monotonic()
    p = opener(*argv, "-i", "virtual", "-c", _channel("node"))
    one_line_error(p, VIRTUAL_REACH, "opener run -i virtual")
    assert p.returncode == 2 and time.monotonic() - t < 10  # not the plant's 30 s wait for a hello


def test_a_realtime_ecu_alone_on_a_virtual_bus_runs_and_says_so(opener):
    p = opener("ecu", "-i", "virtual", "-c", _channel("rt"), "--mode", "realtime", "--duration", "0.3",
               "--no-rt-priority")
    assert p.returncode == 0, p.stderr
    assert "ecu: warning:" in p.stderr and VIRTUAL_REACH in p.stderr and "running alone" in p.stderr


def test_a_replay_whose_ecu_outputs_differ_exits_1(opener, golden):
    """The golden log (BM13) replayed lock-step into another design: its commands differ - MISMATCH, 1."""
    p = opener("replay", golden, "--strategy", "BM2")
    assert "MISMATCH" in p.stdout, p.stdout + p.stderr
    assert p.returncode == 1


def test_track_on_a_named_virtual_bus_is_the_embedded_rig(opener, opened, tmp_path):
    course = tmp_path / "tiny.toml"
    course.write_text('name = "tiny"\nstraight_limit_kmh = 30.0\nlateral_accel_ms2 = 4.0\naccel_ms2 = 2.0\ndecel_ms2 = 2.0\n'
                      '[[segment]]\nlength_m = 40\n')
    ch = _channel("track")
    p = opener("track", "--course-file", course, "--strategy", "BM13", "--runs", "1", "-i", "virtual", "-c", ch,
               "--log-dir", tmp_path, "--json")
    assert p.returncode == 0, p.stderr
    (rep,) = json.loads(p.stdout)
    assert rep["topology"] == "embedded" and rep["bus"] == f"virtual:{ch}" and rep["course_completed"]
    assert {b.channel_id for b in opened} == {ch}
