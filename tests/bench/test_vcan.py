"""Over real SocketCAN vcan0: run natively where vcan0 exists, else in the QEMU guest
(scripts/vcan_vm.sh, which .ci/run uses). Lock-step everywhere timing matters: a
software-emulated guest runs 10-30x slower than the host."""

import itertools
import json
import os
import subprocess
import sys
import threading
import time

import pytest

from dbc.bus.opening import default_bus_available
from dbc.codec import default_codec
from tests.bench.forged_inputs import forged_e2e_inputs, inputs_off_the_calm_run, refused_past_crc
from vehicle_sim.bench.logs.mcap_reader import LogError, ReadReport, iter_frames, read_metadata

pytestmark = [pytest.mark.vcan,
              pytest.mark.skipif(not default_bus_available(), reason="no SocketCAN vcan0 here (see scripts/vcan_vm.sh)")]

BUS = ["-i", "socketcan", "-c", "vcan0"]
SLOW = os.environ.get("OPENER_IN_VCAN_VM") == "1"
ACK = "20" if SLOW else "2"


# An emulated guest runs 10-30x slower than the host: opener_process(..., timeout=VM_TIMEOUT).
VM_TIMEOUT = 1800


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory, opener_process):
    log = tmp_path_factory.mktemp("vcan") / "lockstep.mcap"
    t0 = time.monotonic()
    # 10 s: every process start costs ~20-50 s in the emulated guest, every 1000 ticks ~40 s
    p = opener_process("run", "--no-reference", "--cycle", "hwfet", "--duration", "10", "--strategy", "BM13", *BUS, "--ack-timeout", ACK,
                       "--log", str(log), "--json", timeout=VM_TIMEOUT)
    assert p.returncode == 0, p.stderr
    rep = json.loads(p.stdout)
    print(f"\nvcan0 lock-step, 10 s of HWFET: {time.monotonic() - t0:.0f} s wall, "
          f"{rep['plant_tx_frames'] + rep['ecu_tx_frames']} frames")
    return rep, log


def test_two_processes_in_lockstep_match_the_offline_result(lockstep_run, params):
    from firmware_py.core.calibration import load_calibration
    from vehicle_sim.bench.offline.ecu_adapter import ecu_factory
    from vehicle_sim.driving.cycles import get_cycle
    from vehicle_sim.loop.runner import run_offline
    from vehicle_sim.plant.model import PlantOptions

    rep, _ = lockstep_run
    assert rep["topology"] == "two processes" and rep["bus"] == "socketcan:vcan0"
    off = run_offline(get_cycle("hwfet").truncated(10), ecu_factory(load_calibration(), "BM13"), params, PlantOptions())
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
    # The recorder asked for 4 MiB (the kernel books twice that); 208 KiB, the default cap
    # without SO_RCVBUFFORCE, lost frames when a slow guest stalled it.
    assert int(read_metadata(log)["recorder_rcvbuf_bytes"]) >= 4 << 20
    assert "recorder_missed_frames" not in rep
    assert n == rep["recorded_frames"] == rep["plant_tx_frames"] + rep["ecu_tx_frames"]


def test_ecu_and_plant_started_by_hand_in_two_terminals(tmp_path, root):
    """The README's rehearsal: python -m firmware_py in one terminal, python -m vehicle_sim in another."""
    ecu = subprocess.Popen([sys.executable, "-m", "firmware_py", *BUS, "--exit-on-stop"], stderr=subprocess.PIPE,
                           text=True, cwd=root)
    try:
        p = subprocess.run([sys.executable, "-m", "vehicle_sim", "--cycle", "nedc", "--duration", "15", *BUS,
                            "--ack-timeout", ACK, "--json"], capture_output=True, text=True, timeout=1800, cwd=root)
        assert p.returncode == 0, p.stderr
        rep = json.loads(p.stdout)
        assert rep["ticks"] == 1501 and rep["distance_km"] > 0
        assert ecu.wait(timeout=60) == 0
        assert "1501 steps (stop from the plant)" in ecu.stderr.read()
    finally:
        if ecu.poll() is None:
            ecu.kill()


def safe_stop_gaps(log):
    """For each SAFE_STOP the ECU entered: (log time s, the longest silence on the bus, by the
    recorder's kernel timestamps, of an input it cannot drive without, that was still open
    within a few ticks of it - the plant may resume right after the ECU decided)."""
    codec = default_codec()
    status = codec["EM_Status"]
    essential = {codec[n].frame_id for n in ("VEH_Pedals", "INV_F_Status", "INV_R_Status", "BMS_Status")}
    times: dict[int, list[float]] = {fid: [] for fid in essential}
    onsets, mode = [], 1
    for t_ns, fid, data, _ in iter_frames(log):
        if fid in essential:
            times[fid].append(t_ns * 1e-9)
        elif fid == status.frame_id:
            m = int(status.decode(data)["ecu_mode"])
            if m == 3 and mode != 3:
                onsets.append(t_ns * 1e-9)
            mode = m
    out = []
    for t in onsets:
        gap = 0.0
        for ts in times.values():
            for a, b in itertools.pairwise(ts):
                if a < t and b >= t - 0.03:
                    gap = max(gap, b - a)
        out.append((t, gap))
    return out


@pytest.mark.skipif(SLOW, reason="real time cannot be judged in a software-emulated guest (the plant runs at "
                    "0.15-0.3x real time and its frames reach the sockets once a second: docs/rig.md); "
                    "the real-time paths run on the host over udp_multicast")
def test_realtime_run_completes_without_a_safe_state(tmp_path, opener_process):
    """The ECU waits in INIT (no torque, no fault) until the plant's frames have come, then
    runs NORMAL to the end: no input ever times out on a healthy bus. Emulated (10-30x
    slower, SLOW) the plant cannot keep 10 ms and the ECU rightly degrades and stops; what
    must hold there is that every safe stop had a real gap on the bus behind it."""
    log = tmp_path / "rt.mcap"
    p = opener_process("run", "--no-reference", "--cycle", "nedc", "--duration", "12", "--mode", "realtime", *BUS, "--log", str(log), "--json",
                       timeout=VM_TIMEOUT)
    assert p.returncode == 0, p.stderr
    rep = json.loads(p.stdout)
    codec = default_codec()
    status = codec["EM_Status"]
    modes = [int(status.decode(d)["ecu_mode"]) for _, fid, d, _ in iter_frames(log) if fid == status.frame_id]
    runs = [(m, len(list(g))) for m, g in itertools.groupby(modes)]
    # timing under emulation is reported, not asserted
    print(f"\nvcan0 real time: ECU modes (mode, frames) {runs}; lateness p50 {rep.get('ecu_lateness_p50_us')} us, "
          f"p99 {rep.get('ecu_lateness_p99_us')} us, max {rep.get('ecu_lateness_max_us')} us, "
          f"overruns {rep.get('ecu_overruns')}; {rep.get('ecu_rt_note')}")
    assert runs and runs[0][0] in (0, 1), runs
    assert 0 not in [m for m, _ in runs[1:]], runs  # INIT only before the plant's frames came
    gaps = safe_stop_gaps(log)
    for t, gap in gaps:
        assert gap > 0.08, f"safe stop at {t:.2f} s with no 100 ms gap in an input on the bus ({gap * 1e3:.0f} ms)"
    if not SLOW:
        # Emulated and loaded, the ECU may not even get to hear the plant in 12 s (seen once:
        # 2812 overruns, INIT throughout); natively it must, and run NORMAL to the end.
        assert [m for m, _ in runs if m != 0] == [1], runs


@pytest.mark.skipif(os.geteuid() != 0, reason="ip link set vcan0 down needs root")
def test_vcan0_taken_down_and_up_mid_run(tmp_path, root):
    """The real thing behind the 'busdown' fault: the kernel answers ENETDOWN to every
    socket on vcan0 for a second. In lock-step nothing is lost but time: the plant's
    tick goes unanswered, it retries once the link is up, and the run completes - every
    process counts the errors, none dies, the log is whole, the ECU never stops."""
    log = tmp_path / "down.mcap"
    run = subprocess.Popen([sys.executable, "-m", "vehicle_sim.commands", "run", "--no-reference", "--cycle", "nedc", "--duration", "20",
                            *BUS, "--ack-timeout", ACK, "--log", str(log), "--json"], stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True, cwd=root)
    try:
        sync = default_codec()["SIM_Sync"].frame_id
        t_end = time.monotonic() + 900
        while time.monotonic() < t_end and run.poll() is None:  # a few seconds into the run
            time.sleep(1.0)
            try:
                n = sum(1 for _, fid, _, _ in iter_frames(log, ReadReport()) if fid == sync)
            except LogError:  # not written yet
                continue
            if n > 300:
                break
        subprocess.run(["ip", "link", "set", "vcan0", "down"], check=True)
        time.sleep(1.0)
        subprocess.run(["ip", "link", "set", "vcan0", "up"], check=True)
        out, err = run.communicate(timeout=1200)
    finally:
        subprocess.run(["ip", "link", "set", "vcan0", "up"])
        if run.poll() is None:
            run.kill()
    assert run.returncode == 0, err
    assert "Traceback" not in err
    rep = json.loads(out)
    print(f"\nvcan0 down 1 s in lock-step: retries {rep.get('lockstep_retries')}; plant send errors "
          f"{rep.get('send_errors')}, rx errors {rep.get('rx_errors')}; ECU send errors {rep.get('ecu_send_errors')}, "
          f"rx errors {rep.get('ecu_rx_errors')}; recorder rx errors {rep.get('recorder_rx_errors')}")
    assert rep["ticks"] == 2001 and not rep.get("stopped_early")
    assert rep["lockstep_retries"] >= 1
    assert rep.get("send_errors") or rep.get("rx_errors")
    rr = ReadReport()
    status = default_codec()["EM_Status"]
    modes = {int(status.decode(d)["ecu_mode"]) for _, fid, d, _ in iter_frames(log, rr) if fid == status.frame_id}
    assert not rr.truncated and 3 not in modes, modes


@pytest.mark.parametrize("name", ["ECU killed (lock-step)", "plant killed (lock-step)"])
def test_process_killed_in_lockstep(name, tmp_path):
    """The fault matrix's kill scenarios over real SocketCAN; shortened (the kill at 4 s, not
    15 s, and a shorter acknowledgement timeout) because an emulated guest steps ~30 ticks/s."""
    import dataclasses

    from vehicle_sim.bench.rig.fault_matrix.run import run_scenario
    from vehicle_sim.bench.rig.fault_matrix.scenarios import scenario

    sc = scenario(name)
    node = sc.faults[0].split(":")[1].split("@")[0]
    expect = dataclasses.replace(sc.expect, stop_mentions=sc.expect.stop_mentions.replace("tick 1500", "tick 400"))
    sc = dataclasses.replace(sc, faults=(f"kill:{node}@4",), duration_s=8.0, expect=expect)
    o = run_scenario(sc, {"interface": "socketcan", "channel": "vcan0"}, tmp_path, 8.0 if SLOW else 2.0)
    print(f"\n{name} over vcan0: {o.stop_reason}")
    assert o.passed, [(w, d) for w, ok, d in o.checks if not ok]


def test_track_runs_over_vcan0_and_analyze_reads_their_logs(tmp_path, opener_process):
    """Chapter 5 over real SocketCAN: `opener track` on a short course of one's own (the
    shipped ones take an emulated guest too long), two drivers, then `opener analyze`."""
    course = tmp_path / "short.toml"
    course.write_text('name = "short"\nstraight_limit_kmh = 40\nlateral_accel_ms2 = 4\naccel_ms2 = 2\n'
                      'decel_ms2 = 2\n[[segment]]\nlength_m = 40\n[[segment]]\nradius_m = 25\nangle_deg = 60\n'
                      'grade_pct = 2\n[[segment]]\nlength_m = 30\n')
    p = opener_process("track", "--course-file", str(course), "--strategy", "BM13", "--runs", "2", *BUS,
                       "--ack-timeout", ACK, "--log-dir", str(tmp_path), "--json", timeout=VM_TIMEOUT)
    assert p.returncode == 0, p.stderr
    reps = json.loads(p.stdout)
    assert [r["topology"] for r in reps] == ["two processes"] * 2 and all(r["course_completed"] for r in reps)
    assert not any(r.get("recorder_missed_frames") for r in reps)
    a = opener_process("analyze", *[r["log"] for r in reps], "--out", str(tmp_path / "an"), "--json", "--no-plots",
                       timeout=VM_TIMEOUT)
    assert a.returncode == 0, a.stderr
    rows = json.loads(a.stdout)[0]["runs"]
    for rep, row in zip(reps, rows):
        assert row["energy_kwh"] == pytest.approx(rep["energy_kwh"], rel=1e-3)


def test_attacks_over_vcan0_are_rejected(tmp_path):
    """The attack bench over real SocketCAN, cut down for the emulated guest (1 s of attack
    in 4 s; the first version, 2 s in 8 with the attack-free run beside it, took 9 min there): the
    attacker a third process with its own socket on vcan0, every injected frame rejected for its
    reason, NORMAL kept, the run to its end despite the forged STOPs. The rear torque against an
    attack-free run is test_attacks.py's (on the host, the same code). Its 29-bit frames go; error
    and FD frames do not (vcan0 has the classic MTU, and a socket gets error frames only with an
    error filter), so those two are udp_multicast's there."""
    import dataclasses

    from vehicle_sim.bench.rig.fault_matrix.run import run_scenario
    from vehicle_sim.bench.rig.fault_matrix.scenarios import scenario

    sc = scenario("attack: all at once (two processes)")
    faults = ("spoof:EM_TorqueCmd@2-3", "replay:EM_TorqueCmd@2-3", "spoof:VEH_Pedals@2-3", "forge-stop@2-3",
              "spoof:EM_TorqueCmd@2-3,frame=extended")
    # (its 29-bit frames never reach the plant: SocketCAN's acceptance filters keep them in the kernel,
    # so "plant foreign" is not asked for here - the tally's check that both nodes ignored them is)
    sc = dataclasses.replace(sc, faults=faults, duration_s=4.0, expect=dataclasses.replace(
        sc.expect, torque_kept_nm=None, rejected=tuple(r for r in sc.expect.rejected if r != "plant foreign")))
    o = run_scenario(sc, {"interface": "socketcan", "channel": "vcan0"}, tmp_path, 20.0 if SLOW else 2.0)
    print(f"\nattacks over vcan0: {[(a['attack'], a['injected']) for a in o.attack.get('attacks', [])]}; "
          f"rejected {o.node_rejected.get('ecu')} (ECU), {o.node_rejected.get('plant')} (plant), "
          f"{o.node_rejected.get('plant_foreign')} foreign (plant); {o.wall_s:.0f} s")
    assert o.passed, [(w, d) for w, ok, d in o.checks if not ok]
    assert sum(a["injected"] for a in o.attack["attacks"]) == 6 * 100


def test_pyxcp_measures_and_calibrates_the_ecu_over_vcan0(tmp_path, root):
    """XCP calibration over real SocketCAN: the ECU (python -m firmware_py --xcp) and pyxcp (scripts/xcp_session.py)
    each with its own socket on vcan0. The session is started first (an emulated guest takes its time to
    import pyxcp and read the A2L), the run once it says it is connecting. BM13's α/β become 20/5 at one
    tick K >= 300 (the page switch); the DAQ samples say what /ecu/state says; the log replays byte for
    byte with the writes applied at K. (The switches against runs with either value: tests/bench/test_xcp_rig.py.)"""
    pytest.importorskip("pyxcp")
    pytest.importorskip("pya2l")
    import orjson

    from vehicle_sim.bench.logs.mcap_reader import iter_messages
    from vehicle_sim.bench.logs.replay import replay_lockstep

    a2l, log, out = tmp_path / "em.a2l", tmp_path / "xcp.mcap", tmp_path / "session.json"
    subprocess.run([sys.executable, "-m", "vehicle_sim.commands", "a2l", "-o", str(a2l)], check=True, cwd=root,
                   capture_output=True, timeout=VM_TIMEOUT)
    sess = subprocess.Popen([sys.executable, str(root / "scripts" / "xcp_session.py"), *BUS, "--a2l", str(a2l),
                             "--set", "BM13.alpha_nm=20", "--set", "BM13.beta_nm=5", "--at-tick", "300", "--atomic",
                             "--until-tick", "1200", "--connect-s", "600", "--quiet-s", "60", "--timeout", "10",
                             "--json", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=root)
    try:
        for line in sess.stderr:
            if "connecting" in line:
                break
        rest: list[str] = []
        drain = threading.Thread(target=lambda: rest.append(sess.stderr.read()), daemon=True)
        drain.start()   # a full stderr pipe would stop the master mid-run
        p = subprocess.run([sys.executable, "-m", "vehicle_sim.commands", "run", "--xcp", "--no-reference", "--cycle",
                            "nedc", "--duration", "15", "--strategy", "BM13", *BUS, "--ack-timeout", ACK, "--log",
                            str(log), "--json"], capture_output=True, text=True, cwd=root, timeout=VM_TIMEOUT)
        sess.wait(timeout=VM_TIMEOUT)
        drain.join(timeout=60)
    finally:
        if sess.poll() is None:
            sess.kill()
    assert p.returncode == 0, p.stderr
    assert sess.returncode == 0, [ln for ln in "".join(rest).splitlines() if "xcp_session" in ln or "Error" in ln][-10:]
    rec = json.loads(out.read_text())
    assert rec.get("after") == {"BM13.alpha_nm": 20.0, "BM13.beta_nm": 5.0}, "the session ended before its write was read back"
    writes = [orjson.loads(d) for _, _, d in iter_messages(log, {"/xcp/calibration"})]
    assert [w["symbol"] for w in writes] == ["BM13.alpha_nm", "BM13.beta_nm"] and writes[0]["tick"] == writes[1]["tick"] >= 300
    states = {r["tick"]: r for r in (orjson.loads(d) for _, _, d in iter_messages(log, {"/ecu/state"}))}
    # every P-th step (P: the prescaler the ECU's DAQ budget asks for) from the first sample (when the
    # slow guest's master had its list set up: tick 380 in one run, 661 in another) to the session's
    # end, a sample lost here and there
    ticks = [smp["tick"] for smp in rec["samples"]]
    assert len(ticks) >= 100 and ticks[-1] >= 1100, ticks[:3] + ticks[-3:]
    assert len(ticks) >= 0.9 * ((ticks[-1] - ticks[0]) / rec["prescaler"] + 1), (len(ticks), rec["prescaler"])
    for s in rec["samples"]:
        st = states[s["tick"]]
        assert s["u_f"] == pytest.approx(st["u_f"], abs=1e-6) and s["torque_cmd_rear_nm"] == pytest.approx(
            st["torque_cmd_rear_nm"], rel=1e-6, abs=1e-4)
    cmp, info = replay_lockstep(log)
    assert cmp.ok and info["calibration_writes"] == 2, cmp.first


BABBLE_DRIVE = ("--no-reference", "--cycle", "hwfet", "--duration", "3", "--strategy", "BM13", *BUS, "--ack-timeout", ACK)


@pytest.fixture(scope="module")
def calm_run(tmp_path_factory, opener_process):
    """The babbler tests' drive without a flood, run once for both (each run is minutes in the guest)."""
    log = tmp_path_factory.mktemp("calm") / "calm.mcap"
    calm = opener_process("run", *BABBLE_DRIVE, "--log", str(log), "--json", timeout=VM_TIMEOUT)
    assert calm.returncode == 0, calm.stderr[-3000:]
    return json.loads(calm.stdout), log


@pytest.mark.parametrize("ids", ["random", "rig"])
def test_a_2khz_babbler_on_vcan0_is_ridden_out_and_its_log_replays_identical(tmp_path, opener_process, root, ids, calm_run):
    """scripts/babble.py at 2 kHz beside a lock-step run on vcan0 (cangen vcan0 -g 0.5 -I r -L r -D r;
    or only the rig's own ids with random payloads): the run completes and drives as the same run
    without the flood, and its log replays identical. SocketCAN applies the nodes' acceptance filters
    in the kernel, so no frame off the ECU's ids reaches its code.

    In the emulated guest the flood weighs as a much faster one would on a host. On the rig's own ids
    every node must look at every frame, and the guest's two emulated cores cannot: the nodes' queues
    overflow (the lock-step retries every tick) and so does the recorder's - then, and only then, the
    log may lack frames, and replay must say so (the recorder counted them), while every ECU frame it
    holds still replays identical."""
    from vehicle_sim.bench.logs.replay import replay_lockstep

    drive = BABBLE_DRIVE
    babbler = subprocess.Popen([sys.executable, "scripts/babble.py", *BUS, "--rate", "2000", "--ids", ids],
                               cwd=root, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(2 if SLOW else 0.5)
        assert babbler.poll() is None, babbler.stderr.read() if babbler.stderr else ""
        p = opener_process("run", *drive, "--log", str(tmp_path / "flood.mcap"), "--json", timeout=VM_TIMEOUT)
    finally:
        babbler.terminate()
        out, _ = babbler.communicate(timeout=60)
    assert p.returncode == 0, p.stderr[-3000:]
    sent = json.loads(out.strip().splitlines()[-1])["sent"]
    flood, (quiet, calm_log) = json.loads(p.stdout), calm_run
    cmp, _ = replay_lockstep(tmp_path / "flood.mcap")
    lack = cmp.completeness
    node_drops = (flood.get("ecu_rx_queue_drops") or 0) + (flood.get("plant_rx_queue_drops") or 0)
    print(f"\nvcan0, 2 kHz babbler ({ids} ids), 3 s of HWFET: {sent} babbler frames, wall {flood['wall_s']:.1f} s "
          f"(calm {quiet['wall_s']:.1f} s), retries {flood['lockstep_retries']}, energy {flood['energy_kwh']:.7f} "
          f"vs {quiet['energy_kwh']:.7f} kWh; frames the nodes' kernel queues dropped: ECU "
          f"{flood.get('ecu_rx_queue_drops')}, plant {flood.get('plant_rx_queue_drops')}; replay "
          f"{cmp.identical}/{cmp.compared} identical, {cmp.result}"
          f"{' (' + lack.line() + ')' if lack and lack.line() else ''}; left out {cmp.left_out.get('foreign', 0)} "
          f"foreign, {cmp.left_out.get('sync_forged', 0)} forged syncs; foreign frames that reached the ECU's code "
          f"{flood['ecu_foreign_frames']}")
    assert quiet["energy_kwh"] > 0 and flood["ecu_steps"] == quiet["ecu_steps"]
    # Frames on the ECU's E2E-only input ids that pass their CRC though the plant never sent them
    # (tests/bench/forged_inputs.py): over the guest's minutes of flood on the rig's own ids some do; the
    # lock-step's per-tick arbitration refuses each one beside a genuine frame or outside its schedule.
    forged_inputs = forged_e2e_inputs(tmp_path / "flood.mcap", flood)
    print(f"  frames on the ECU's E2E-only input ids passing the CRC that the plant did not send: {forged_inputs}; "
          f"refused past their CRC {refused_past_crc(flood)}")
    if node_drops == 0:
        # no forged value taken: every input frame the ECU took is the calm run's of that tick
        assert inputs_off_the_calm_run(tmp_path / "flood.mcap", calm_log) == []
        assert flood["energy_kwh"] == pytest.approx(quiet["energy_kwh"], rel=0.001)
    else:
        # A node whose kernel queue overflowed lost genuine frames (a flood on its own ids cannot be
        # filtered out), and a forged frame may have stood in for one: the drive may differ, as an ECU's
        # on a real bus would. The run says why (the drops, printed above), and replay shows the ECU did
        # exactly what its log says (below).
        assert ids == "rig"
    if ids == "random":
        # The kernel's filters take effect when python-can sets them, just after it binds the socket:
        # the few frames of the flood that arrive in between reach the ECU's code (and are refused there).
        assert flood["ecu_foreign_frames"] < 10, flood["ecu_foreign_frames"]
        # The recorder listens to everything, the flood included, and the recorder gate paces only the
        # rig's own frames: where the emulated guest runs slow (one CI run: 253 s of wall time for 3 s
        # of drive, against 35 s in others) the recorder's queue overflows with the flood and may drop
        # some of the rig's frames too. Then, and only then, the log may lack frames, and replay must
        # say so (INCOMPLETE, the recorder's count) - never a silent mismatch.
        if lack is not None and lack.kernel_drops > 0:
            assert cmp.incomplete, (cmp.result, cmp.first, lack.line())
        else:
            assert cmp.ok and cmp.identical == cmp.compared > 0, (cmp.result, cmp.first, lack.line() if lack else None)
    else:
        # identical, or INCOMPLETE, saying what it lacks (frames the recorder's queue dropped; over minutes
        # of flood, a few forgeries that pass the E2E CRC and read as counter gaps); ECU frames that differ
        # only where the recorder lost some of their inputs: never a mismatch the log does not explain
        assert cmp.ok or cmp.incomplete, (cmp.result, cmp.first)
        # (a frame the ECU's own full queue dropped is in the log, and replay's ECU takes it: where the
        # ECU's queue dropped frames its steps may differ from the log's, as the run reports)
        assert cmp.differing == cmp.missing == 0 or lack.kernel_drops > 0 or flood.get("ecu_rx_queue_drops"), (
            cmp.result, cmp.first, lack.line())
