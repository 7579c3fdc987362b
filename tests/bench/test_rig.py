"""`opener run`, record, replay and the python-can plugins, on buses this machine has."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

from dbc import load_database
from dbc.codec import default_codec
from tests.netns import netns_ok
from vehicle_sim.bench.logs.mcap_reader import ReadReport, iter_frames, iter_messages

SIM_KEYS = {"cycle", "strategy", "duration_s", "distance_km", "dsoc_pct", "energy_kwh", "kwh_per_100km", "switches",
            "switches_per_s", "min_dt_s", "speed_rms_error_kmh", "wall_s", "log"}


@pytest.fixture(scope="module")
def embedded_run(tmp_path_factory, opener_process):
    log = tmp_path_factory.mktemp("run") / "run.mcap"
    p = opener_process("run", "--no-reference", "--cycle", "ftp75", "--duration", "40", "--strategy", "BM2", "--embedded",
                       "--log", str(log), "--json")
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout), log


def test_run_reports_like_simulate_plus_log(embedded_run):
    rep, log = embedded_run
    assert set(rep) >= SIM_KEYS
    assert rep["log"] == str(log) and log.exists()
    assert rep["topology"] == "embedded" and rep["bus"].startswith("virtual:")


def test_log_holds_every_frame_both_nodes_sent_and_decodes(embedded_run):
    rep, log = embedded_run
    sent = rep["plant_tx_frames"] + rep["ecu_tx_frames"]
    assert rep["recorded_frames"] == sent
    db = load_database()
    codec = default_codec()
    by_id = {}
    rr = ReadReport()
    for _t, fid, data, _ in iter_frames(log, rr):
        by_id[fid] = by_id.get(fid, 0) + 1
        db.decode_message(fid, data)            # every frame decodes with the DBC
        m = codec.by_id[fid]
        assert m.check(data) is None            # and passes its E2E check
    assert not rr.truncated
    assert sum(by_id.values()) == sent
    tx = {int(k, 16): v for k, v in {**rep["plant_tx_by_id"], **rep["ecu_tx_by_id"]}.items()}
    assert by_id == {k: v for k, v in tx.items() if v}
    topics = ReadReport()
    list(iter_messages(log, None, topics))
    assert topics.topics["/ecu/state"] == rep["ecu_steps"]
    assert topics.topics["/can/EM_TorqueCmd"] == by_id[codec["EM_TorqueCmd"].frame_id]


def test_lockstep_over_the_bus_equals_the_offline_result(embedded_run, params):
    from firmware_py.core.calibration import load_calibration
    from vehicle_sim.bench.offline.ecu_adapter import ecu_factory
    from vehicle_sim.driving.cycles import get_cycle
    from vehicle_sim.loop.runner import run_offline
    from vehicle_sim.plant.model import PlantOptions

    rep, _ = embedded_run
    off = run_offline(get_cycle("ftp75").truncated(40), ecu_factory(load_calibration(), "BM2"), params, PlantOptions())
    assert rep["energy_kwh"] == pytest.approx(off.metrics["energy_kwh"], rel=0.001)
    assert rep["dsoc_pct"] == pytest.approx(off.metrics["dsoc_pct"], rel=0.001)


def test_replay_of_the_golden_log_is_identical(golden, opener_process):
    p = opener_process("replay", str(golden))
    assert p.returncode == 0, p.stdout + p.stderr
    assert "differing 0" in p.stdout and "result: identical" in p.stdout


def test_replay_detects_a_different_ecu(golden, opener_process):
    p = opener_process("replay", str(golden), "--strategy", "BM5")
    assert p.returncode == 1 and "first difference: tick" in p.stdout and "MISMATCH" in p.stdout


def test_replay_of_a_truncated_log(tmp_path, golden, opener_process):
    cut = tmp_path / "cut.mcap"
    data = golden.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    p = opener_process("replay", str(cut))
    assert p.returncode == 0, p.stdout
    assert "truncated" in p.stdout and "identical" in p.stdout
    assert "Traceback" not in p.stderr


def test_replay_of_bad_files_is_one_line(tmp_path, one_line_error, opener):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap at all")
    one_line_error(opener("replay", str(junk)), "not an MCAP file")
    one_line_error(opener("replay", str(tmp_path / "none.mcap")), "cannot read log")


def test_python_can_logger_and_player_use_the_mcap_plugin(tmp_path):
    f = tmp_path / "plugin.mcap"
    with can.Logger(f) as w:  # the writer registered for .mcap
        for i in range(50):
            w.on_message_received(can.Message(timestamp=1000.0 + i * 0.01, arbitration_id=0x120 + i % 2,
                                              data=bytes([i]) * 8, is_extended_id=False))
    msgs = list(can.LogReader(f))
    assert len(msgs) == 50 and msgs[7].data == bytes([7]) * 8 and msgs[7].arbitration_id == 0x121
    p = subprocess.run([sys.executable, "-m", "can.player", "-i", "virtual", "-c", "t", str(f)],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    # SIG_DFL in the child: a shell's background job would otherwise hand it SIGINT ignored.
    proc = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "virtual", "-c", "t", "-f", str(tmp_path / "l.mcap")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    # Interrupt only once the logger is running (a cold interpreter may take seconds to import).
    t_end = time.monotonic() + 120
    seen = ""
    while "Can Logger" not in seen and time.monotonic() < t_end and proc.poll() is None:
        seen += proc.stdout.readline()
    assert "Can Logger" in seen, seen + proc.stderr.read()
    while not (tmp_path / "l.mcap").exists() and time.monotonic() < t_end:  # the writer is open
        time.sleep(0.1)
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=60)
    assert (tmp_path / "l.mcap").read_bytes()[:8] == b"\x89MCAP0\r\n"
    rr = ReadReport()
    list(iter_frames(tmp_path / "l.mcap", rr))
    assert not rr.truncated


def test_opener_record_stops_cleanly(tmp_path, opener):
    f = tmp_path / "rec.mcap"
    with can.Bus(interface="virtual", channel="x"):  # a node of this process there (alone on it, record is refused)
        p = opener("record", "-i", "virtual", "-c", "x", str(f), "--duration", "1")
    assert p.returncode == 0, p.stderr
    assert f.read_bytes()[-8:] == b"\x89MCAP0\r\n"  # finished: footer written


def test_missing_bus_says_how_to_create_it(one_line_error, opener):
    if os.path.exists("/sys/class/net/vcan9"):
        pytest.skip("vcan9 exists here")
    one_line_error(opener("ecu", "-i", "socketcan", "-c", "vcan9"), "vcan9")
    p = opener("run", "--cycle", "nedc", "-i", "socketcan", "-c", "vcan9")
    one_line_error(p, "vcan9")
    assert "setup_vcan.sh" in p.stderr or "SocketCAN" in p.stderr


def test_sigterm_ends_the_run_cleanly_with_a_report(tmp_path, root):
    log = tmp_path / "term.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "vehicle_sim.commands", "run", "--no-reference", "--cycle", "nedc", "--embedded",
                             "--log", str(log), "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=root)
    t_end = time.monotonic() + 120
    while not (log.exists() and log.stat().st_size > 200_000) and time.monotonic() < t_end:
        time.sleep(0.2)  # driving and recording (a cold interpreter beside a second job takes a while)
    time.sleep(1)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    rep = json.loads(out)
    assert rep["stopped_early"] and 0 < rep["duration_s"] < 1180
    rr = ReadReport()
    n = sum(1 for _ in iter_frames(log, rr))
    assert not rr.truncated and n == rep["recorded_frames"] == rep["plant_tx_frames"] + rep["ecu_tx_frames"]


def test_kill_9_loses_at_most_the_last_second_and_every_reader_goes_on(tmp_path, opener_process, root):
    """The recorder flushes a complete MCAP chunk once a second: SIGKILL costs at most that."""
    log = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "vehicle_sim.commands", "run", "--no-reference", "--cycle", "ftp75", "--embedded",
                             "--log", str(log), "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=root)
    t_end = time.monotonic() + 120
    while not (log.exists() and log.stat().st_size > 200_000) and time.monotonic() < t_end:
        time.sleep(0.2)  # running and recording (a cold interpreter takes a while)
    time.sleep(2.5)
    t_kill = time.time()
    proc.kill()
    proc.communicate(timeout=60)
    rr = ReadReport()
    frames = list(iter_frames(log, rr, publish_time=True))  # a lock-step log: publish_time is the receive time
    assert rr.truncated and "s into the log" in rr.where, rr.where
    lost_s = t_kill - frames[-1][0] * 1e-9
    assert 0.0 <= lost_s <= 1.3, lost_s  # one flush interval, and the writer thread's scheduling
    assert len(frames) > 5000
    p = opener_process("replay", str(log))
    assert p.returncode == 0 and "truncated" in p.stdout and "identical" in p.stdout, p.stdout + p.stderr
    p = subprocess.run([sys.executable, "-m", "can.player", "-i", "virtual", "-c", "kill9", str(log)],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0 and "truncated" in p.stderr and "Traceback" not in p.stderr, p.stderr


def test_a_log_that_cannot_be_written_does_not_stop_the_run(tmp_path, opener_process):
    """An unwritable place: said at once on stderr, the run goes on and reports, exit 4."""
    (tmp_path / "afile").write_text("not a directory")
    p = opener_process("run", "--no-reference", "--cycle", "nedc", "--duration", "20", "--embedded",
                       "--log", str(tmp_path / "afile" / "x.mcap"), "--json")
    assert p.returncode == 4, p.stderr
    assert "Traceback" not in p.stderr and "recording stopped" in p.stderr and "keep running" in p.stderr
    rep = json.loads(p.stdout)
    assert rep["duration_s"] == pytest.approx(20.0, abs=0.02) and rep["distance_km"] > 0
    assert "is not a directory" in rep["recording_error"]


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_a_full_disk_mid_run_stops_the_recording_not_the_run(opener_process):
    p = opener_process("run", "--no-reference", "--cycle", "nedc", "--duration", "60", "--embedded", "--log", "/dev/full")
    assert p.returncode == 4, p.stderr
    assert "No space left on device" in p.stderr and "keep running" in p.stderr and "Traceback" not in p.stderr
    assert "ΔSOC" in p.stdout and "RECORDING: recording to /dev/full stopped" in p.stdout
    assert "recorded 0 (" in p.stdout  # nothing reached the 'disk': the report does not claim otherwise


class DroppingBus(can.BusABC):
    """A real virtual bus whose sends drop chosen frames (for the retry protocol)."""

    def __init__(self, channel, drop):
        self._bus = can.Bus(interface="virtual", channel=channel)
        self.drop = drop
        super().__init__(channel=channel)

    def send(self, msg, timeout=None):
        if not self.drop(msg):
            self._bus.send(msg, timeout)

    def _recv_internal(self, timeout):
        return self._bus.recv(timeout), False

    def shutdown(self):
        self._bus.shutdown()
        super().shutdown()


def _lockstep_with_drops(drop, n_ticks=300, stall_s=10.0):
    from firmware_py.core.calibration import load_calibration
    from firmware_py.core.energy_manager import EnergyManager
    from firmware_py.runtime import EcuRuntime
    from vehicle_sim.driving.cycles import get_cycle
    from vehicle_sim.loop.runner import run_offline
    from vehicle_sim.node.can_node import LockstepMaster
    from vehicle_sim.plant.model import PlantOptions
    from vehicle_sim.plant.parameters import load_params

    ch = f"drop-{time.monotonic_ns()}"
    codec = default_codec()
    ecu_bus = DroppingBus(ch, drop)
    plant_bus = can.Bus(interface="virtual", channel=ch)
    rt = EcuRuntime(EnergyManager(load_calibration(), "BM13"), codec, ecu_bus)
    th = threading.Thread(target=rt.run_lockstep, kwargs={"exit_on_stop": True}, daemon=True)
    th.start()
    holder = {}

    def make(plant):
        holder["m"] = LockstepMaster(codec, plant_bus, ack_timeout_s=0.3, stall_s=stall_s)
        return holder["m"]

    try:
        res = run_offline(get_cycle("nedc").truncated(n_ticks / 100), make, load_params(), PlantOptions())
    finally:
        rt.stop_event.set()
        th.join(timeout=5)
        ecu_bus.shutdown()
        plant_bus.shutdown()
    return res, holder["m"], rt


def _ack_tick(msg) -> int | None:
    from dbc.codec import default_codec
    from dbc.lockstep import read_ack

    ack = read_ack(default_codec(), bytes(msg.data))
    return ack[0] if ack else None


def test_a_lost_ack_is_retried_once():
    dropped = []

    def drop(msg):
        if msg.arbitration_id == 0x11 and _ack_tick(msg) == 120 and not dropped:
            dropped.append(1)
            return True
        return False

    res, master, rt = _lockstep_with_drops(drop)
    assert master.port.stats.retries == 1 and rt.summary.duplicates == 1
    assert rt.summary.steps == res.series["t"].size  # no tick stepped twice


def test_an_ack_lost_for_good_stops_the_run_at_the_deadline_naming_the_tick():
    from vehicle_sim.node.can_node import LockstepError

    def drop(msg):
        return msg.arbitration_id == 0x11 and _ack_tick(msg) == 77

    t0 = time.monotonic()
    with pytest.raises(LockstepError, match=r"tick 77 .*no acknowledgement from the energy manager in 1\.\d s and \d+ retries"):
        _lockstep_with_drops(drop, stall_s=1.0)
    assert time.monotonic() - t0 < 10  # at the stall deadline, not before it and not long after


@pytest.mark.skipif(not netns_ok(), reason="needs root to make a private network namespace")
def test_two_processes_over_udp_multicast_in_a_private_netns(tmp_path, params, root):
    pytest.importorskip("msgpack")
    log = tmp_path / "udp.mcap"
    script = ("ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo && "
              f"{sys.executable} -m vehicle_sim.commands run --no-reference --cycle nedc --duration 20 --strategy BM13 "
              f"-i udp_multicast -c 239.74.163.2 --log {log} --json")
    p = subprocess.run(["unshare", "-n", "sh", "-c", script], capture_output=True, text=True, timeout=300, cwd=root)
    assert p.returncode == 0, p.stderr
    rep = json.loads(p.stdout)
    assert rep["topology"] == "two processes"
    from firmware_py.core.calibration import load_calibration
    from vehicle_sim.bench.offline.ecu_adapter import ecu_factory
    from vehicle_sim.driving.cycles import get_cycle
    from vehicle_sim.loop.runner import run_offline
    from vehicle_sim.plant.model import PlantOptions

    off = run_offline(get_cycle("nedc").truncated(20), ecu_factory(load_calibration(), "BM13"), params, PlantOptions())
    assert rep["energy_kwh"] == pytest.approx(off.metrics["energy_kwh"], rel=0.001)
    # udp_multicast may drop frames in bursts (docs/rig.md, measured facts); the lock-step retry covers lost acks
    assert rep["recorded_frames"] >= 0.98 * (rep["plant_tx_frames"] + rep["ecu_tx_frames"])


def test_realtime_replay_onto_a_bus_with_a_lockstep_ecu_listening(golden):
    """--realtime: the plant's frames paced by their recorded times (10x faster), an ECU on the bus answers."""
    from firmware_py.core.calibration import load_calibration
    from firmware_py.core.energy_manager import EnergyManager
    from firmware_py.runtime import EcuRuntime
    from vehicle_sim.bench.logs.replay import replay_realtime

    ch = f"rt-replay-{time.monotonic_ns()}"
    ecu_bus, rep_bus = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    rt = EcuRuntime(EnergyManager(load_calibration(), "BM13"), default_codec(), ecu_bus)
    th = threading.Thread(target=rt.run_lockstep, kwargs={"exit_on_stop": True}, daemon=True)
    th.start()
    t0 = time.monotonic()
    try:
        cmp, info = replay_realtime(golden, rep_bus, speed=10.0, collect_s=10.0)
    finally:
        rt.stop_event.set()
        th.join(timeout=5)
        ecu_bus.shutdown()
        rep_bus.shutdown()
    wall = time.monotonic() - t0
    assert info["ticks_in_log"] == 3001
    assert cmp.compared > 3000 and cmp.differing == 0 and cmp.missing == 0
    assert wall > 2.5  # 30 s of log at 10x: paced, not as fast as possible


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_the_rigs_children_end_with_a_rig_killed_by_sigkill(root):
    code = ("import subprocess, sys, time\n"
            "from vehicle_sim.bench.rig.two_process import _child_setup\n"
            "p = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)'], preexec_fn=_child_setup(None))\n"
            "print(p.pid, flush=True)\n"
            "time.sleep(60)\n")
    rig = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=root)
    child = int(rig.stdout.readline())
    rig.kill()
    rig.wait()
    t_end = time.monotonic() + 10
    state = "S"
    while time.monotonic() < t_end:
        try:
            status = Path(f"/proc/{child}/status").read_text()
            state = next(ln for ln in status.splitlines() if ln.startswith("State:")).split()[1]
        except FileNotFoundError:
            state = "gone"
        if state in ("Z", "X", "gone"):
            break
        time.sleep(0.1)
    if state not in ("Z", "X", "gone"):
        os.kill(child, signal.SIGKILL)
    assert state in ("Z", "X", "gone"), state  # ended (a zombie until init reaps it)
