"""Over real SocketCAN vcan0: run natively where vcan0 exists, else in the QEMU guest
(scripts/vcan_vm.sh, which .ci/run uses). Lock-step everywhere timing matters: a
software-emulated guest runs 10-30x slower than the host."""

import json
import os
import subprocess
import sys
import time

import pytest

from conftest import ROOT
from dbc.bus import default_bus_available
from dbc.codec import default_codec
from vehicle_sim.bench.mcap_log import ReadReport, iter_frames

pytestmark = [pytest.mark.vcan,
              pytest.mark.skipif(not default_bus_available(), reason="no SocketCAN vcan0 here (see scripts/vcan_vm.sh)")]

BUS = ["-i", "socketcan", "-c", "vcan0"]
SLOW = os.environ.get("OPENER_IN_VCAN_VM") == "1"
ACK = "20" if SLOW else "2"


def opener(*args, timeout=1800):
    return subprocess.run([sys.executable, "-m", "vehicle_sim.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory):
    log = tmp_path_factory.mktemp("vcan") / "lockstep.mcap"
    t0 = time.monotonic()
    p = opener("run", "--cycle", "ftp75", "--duration", "60", "--strategy", "BM13", *BUS, "--ack-timeout", ACK,
               "--log", str(log), "--json")
    assert p.returncode == 0, p.stderr
    rep = json.loads(p.stdout)
    print(f"\nvcan0 lock-step, 60 s of FTP-75: {time.monotonic() - t0:.0f} s wall, "
          f"{rep['plant_tx_frames'] + rep['ecu_tx_frames']} frames")
    return rep, log


def test_two_processes_in_lockstep_match_the_offline_result(lockstep_run, params):
    from firmware_py.calibration import load_calibration
    from vehicle_sim.bench.ecu_adapter import ecu_factory
    from vehicle_sim.bench.runner import run_offline
    from vehicle_sim.cycles import get_cycle
    from vehicle_sim.plant import PlantOptions

    rep, _ = lockstep_run
    assert rep["topology"] == "two processes" and rep["bus"] == "socketcan:vcan0"
    off = run_offline(get_cycle("ftp75").truncated(60), ecu_factory(load_calibration(), "BM13"), params, PlantOptions())
    assert rep["energy_kwh"] == pytest.approx(off.metrics["energy_kwh"], rel=0.001)
    assert rep["dsoc_pct"] == pytest.approx(off.metrics["dsoc_pct"], rel=0.001)
    assert rep["lockstep_retries"] == 0


def test_the_log_holds_every_frame_both_processes_sent(lockstep_run):
    rep, log = lockstep_run
    rr = ReadReport()
    codec = default_codec()
    n = 0
    for _, fid, data, _ in iter_frames(log, rr):
        assert codec.by_id[fid].check(data) is None
        n += 1
    assert not rr.truncated
    assert n == rep["recorded_frames"] == rep["plant_tx_frames"] + rep["ecu_tx_frames"]


def test_ecu_and_plant_started_by_hand_in_two_terminals(tmp_path):
    """The README's rehearsal: python -m firmware_py in one terminal, python -m vehicle_sim in another."""
    ecu = subprocess.Popen([sys.executable, "-m", "firmware_py", *BUS, "--exit-on-stop"], stderr=subprocess.PIPE,
                           text=True, cwd=ROOT)
    try:
        p = subprocess.run([sys.executable, "-m", "vehicle_sim", "--cycle", "nedc", "--duration", "15", *BUS,
                            "--ack-timeout", ACK, "--json"], capture_output=True, text=True, timeout=1800, cwd=ROOT)
        assert p.returncode == 0, p.stderr
        rep = json.loads(p.stdout)
        assert rep["ticks"] == 1501 and rep["distance_km"] > 0
        assert ecu.wait(timeout=60) == 0
        assert "1501 steps (stop from the plant)" in ecu.stderr.read()
    finally:
        if ecu.poll() is None:
            ecu.kill()


def test_realtime_run_completes_without_a_safe_state(tmp_path):
    log = tmp_path / "rt.mcap"
    p = opener("run", "--cycle", "nedc", "--duration", "12", "--mode", "realtime", *BUS, "--log", str(log), "--json")
    assert p.returncode == 0, p.stderr
    rep = json.loads(p.stdout)
    codec = default_codec()
    status = codec["EM_Status"]
    modes = [status.decode(d)["ecu_mode"] for _, fid, d, _ in iter_frames(log) if fid == status.frame_id]
    assert modes and all(m == 1 for m in modes)  # NORMAL throughout: no safe state
    # timing under emulation is reported, not asserted
    print(f"\nvcan0 real time: ECU lateness p50 {rep.get('ecu_lateness_p50_us')} us, p99 {rep.get('ecu_lateness_p99_us')} us, "
          f"max {rep.get('ecu_lateness_max_us')} us, overruns {rep.get('ecu_overruns')}; {rep.get('ecu_rt_note')}")
