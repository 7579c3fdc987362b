"""The freshness session on the real rig, against a third node that only copies frames, and
after a gap longer than the freshness window (docs/security.md, "The handshake as a state
machine" and "Losing sync, and the way back").

* Every handshake frame (SIM_FvSync, EM_FvSync) re-sent once and ten times by the attacker
  node (``--fault copy:...``): the session is set up and the run drives as without it - in
  lock-step the rear torque of every tick within 1 Nm of the attack-free run - embedded and in
  two processes over udp_multicast in a private network namespace, lock-step and real time.
  (Before: no session at all in real time, and a lock-step run ending after 30 s with "no
  energy manager answered".)
* VEH_Pedals not sent for 11 s and for 60 s (more than ACCEPT_WINDOW frames): SAFE_STOP during
  the gap as the supervision decides, then a resynchronisation (logged) and NORMAL again as soon
  as the supervision's own recovery allows (before: SAFE_STOP until a restart).

Everything is read back from the run's report and MCAP log."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from dbc.codec import default_codec
from firmware_py.core.signals import EcuMode
from tests.netns import NETNS, NETNS_WHY, netns_ok
from vehicle_sim.bench.logs.mcap_reader import iter_messages
from vehicle_sim.bench.logs.mcap_schema import EVENT_TOPIC, STATE_TOPIC
from vehicle_sim.bench.rig.fault_matrix.judge import rear_torque_by_tick

COPIES = ("--fault", "copy:SIM_FvSync@0,times={n}", "--fault", "copy:EM_FvSync@0,times={n}")
DURATION = 20.0        # NEDC: standing for 11 s, then the first acceleration (torque to disturb)
# The supervision's own way back (10 ms frames): valid frames for recover_periods periods in a row.
RECOVER_TICKS = tomllib.loads((Path(__file__).resolve().parents[2] / "firmware_py" / "cal" / "ecu.toml")
                              .read_text())["supervision"]["recover_periods"]
RESYNC_TICKS = 10      # what the resynchronisation may add to it: 100 ms
CMD_ID = hex(default_codec()["EM_TorqueCmd"].frame_id)


def copies(n: int) -> list[str]:
    return [a.format(n=n) for a in COPIES]


def run(opener, log, *extra, duration: float = DURATION, mode: str = "lockstep"):
    p = opener("run", "--embedded", "--cycle", "nedc", "--duration", duration, "--mode", mode, "--json",
               "--no-reference", "--no-progress", "--log", log, *extra, timeout=240)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)


def modes(log) -> dict[int, int]:
    return {r["tick"]: r["ecu_mode"] for r in (json.loads(d) for _, _, d in iter_messages(log, {STATE_TOPIC}))}


def lines(log) -> list[str]:
    return [json.loads(d).get("message", "") for _, _, d in iter_messages(log, {EVENT_TOPIC})]


@pytest.fixture(scope="module")
def attack_free(opener, tmp_path_factory):
    log = tmp_path_factory.mktemp("attack-free") / "run.mcap"
    run(opener, log)
    return log


def assert_undisturbed(rep: dict, log, ref_log, every_tick: bool = True) -> None:
    assert rep["attacker"]["injected"] > 0, rep["attacker"]
    assert rep["plant_secoc"]["sessions"] == 1 and rep["ecu_secoc"]["sessions"] == 1
    assert not rep["ecu_secoc"]["rejected"] and not rep["plant_secoc"]["rejected"]
    got, ref = rear_torque_by_tick(log), rear_torque_by_tick(ref_log)
    ticks = [k for k in ref if k in got]
    assert len(ticks) >= (len(ref) if every_tick else 0.98 * len(ref))
    assert max(abs(ref[k]) for k in ref) > 5.0  # there was torque to disturb
    dev = max(abs(got[k] - ref[k]) for k in ticks)
    assert dev <= 1.0, f"rear torque {dev:.2f} Nm off the attack-free run"


@pytest.mark.parametrize("n", [1, 10])
def test_copied_handshake_frames_change_nothing_in_lockstep(opener, tmp_path, attack_free, n):
    log = tmp_path / "copies.mcap"
    rep = run(opener, log, *copies(n))
    assert_undisturbed(rep, log, attack_free)
    assert modes(log) == modes(attack_free)


def test_copied_handshake_frames_change_nothing_in_real_time(opener, tmp_path):
    log = tmp_path / "copies.mcap"
    rep = run(opener, log, *copies(10), duration=6.0, mode="realtime")
    assert rep["attacker"]["injected"] >= 30 and rep["plant_secoc"]["sessions"] == rep["ecu_secoc"]["sessions"] == 1
    m = modes(log)
    # NEDC stands still for these 6 s: the ECU gets its session and stays NORMAL (the old code never got
    # one: 0 of 2010 ticks NORMAL). How long the handshake takes is the machine's (one loaded CI run:
    # 65 ticks), so the copies are judged from the first NORMAL tick on.
    ticks = sorted(m)
    first = next((k for k in ticks if m[k] == int(EcuMode.NORMAL)), None)
    assert first is not None and first - ticks[0] <= 300, m   # a session within 3 s
    after = [m[k] for k in ticks if k >= first]
    assert sum(v == int(EcuMode.NORMAL) for v in after) >= 0.95 * len(after), m
    # Its torque commands went out, from the session on (none can before it: they are authenticated).
    t_first = next(t for _, t, d in iter_messages(log, {STATE_TOPIC}) if json.loads(d)["tick"] == first)
    sent = sum(1 for _, t, _ in iter_messages(log, {"/can/EM_TorqueCmd"}) if t >= t_first)
    assert sent >= 0.95 * len(after), (sent, len(after))


def _netns_run(tmp_path, mode: str, n: int, duration: float, group: str):
    log = tmp_path / "run.mcap"
    cmd = ["unshare", "-n", "sh", "-c", NETNS, "sh", sys.executable, "-m", "vehicle_sim.commands", "run",
           "-i", "udp_multicast", "-c", group, "--cycle", "nedc", "--duration", str(duration), "--mode", mode,
           "--json", "--no-reference", "--no-progress", "--log", str(log), *copies(n)]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr
    return json.loads(p.stdout), log


@pytest.mark.skipif(not netns_ok(), reason=NETNS_WHY)
def test_copied_handshake_frames_change_nothing_between_processes_in_lockstep(tmp_path, attack_free):
    """The attacker a third process with its own socket; lock-step over udp_multicast matches the
    embedded run tick for tick (test_attacks.py), so the attack-free run is the embedded one."""
    rep, log = _netns_run(tmp_path, "lockstep", 10, DURATION, "239.74.163.7")
    assert_undisturbed(rep, log, attack_free, every_tick=False)


@pytest.mark.skipif(not netns_ok(), reason=NETNS_WHY)
def test_copied_handshake_frames_change_nothing_between_processes_in_real_time(tmp_path):
    rep, _log = _netns_run(tmp_path, "realtime", 10, 6.0, "239.74.163.8")
    assert rep["attacker"]["injected"] >= 30 and rep["plant_secoc"]["sessions"] == 1
    assert rep["ecu_secoc"]["sessions"] == 1
    # Torque commanded in most steps (a blocked session commands none: 0 of 2010 ticks before the fix);
    # the first steps, until the one session is set up, command nothing: 0.3-0.9 s of the 6 s on a
    # loaded machine (599 of 676 steps in one run with a second test job beside it).
    assert rep["ecu_tx_by_id"][CMD_ID] >= 0.75 * rep["ecu_steps"]


# -- a gap longer than the window ----------------------------------------------------------------
def assert_recovered(rep: dict, log, start_tick: int, end_tick: int, offset: int = 0,
                     realtime: bool = False) -> None:
    """``offset``: how many ticks the ECU's own tick count may run ahead of the plant's, whose clock
    the gap is on (lock-step: none; real time: each node counts from its own start). In real time the
    resync's frames take the machine's time, not the ticks': beside a second job the handshake may
    take a few hundred ms, so the bounds are a second, not 100 ms (the defect, SAFE_STOP until a
    restart, fails both)."""
    slack = 100 if realtime else RESYNC_TICKS
    m = modes(log)
    assert int(EcuMode.SAFE_STOP) in {m[k] for k in range(start_tick + 20 + offset, end_tick) if k in m}
    normal = next(k for k in sorted(m) if k >= end_tick and m[k] == int(EcuMode.NORMAL))
    late = normal - end_tick - offset
    assert late <= RECOVER_TICKS + slack, f"NORMAL {late} ticks after the gap"
    after = [m[k] == int(EcuMode.NORMAL) for k in sorted(m) if k >= normal]
    if realtime:   # a late input frame beside a second job is a DEGRADED tick of its own, not this defect
        assert sum(after) >= 0.95 * len(after) and after[-1], after
    else:
        assert all(after)
    ecu = rep["ecu_secoc"]
    # Each genuine frame refused after the gap is 10 ms without authenticated pedals (lock-step: 100 ms at most).
    assert ecu["sessions"] == 2 and ecu["lost_sync"] == 1
    assert 1 <= ecu["rejected"]["VEH_Pedals"]["bad_mac"] <= slack, ecu["rejected"]
    said = lines(log)
    assert any("VEH_Pedals: freshness sync lost" in s for s in said), said
    assert any("freshness session 2 set up (resync: the energy manager lost freshness sync on VEH_Pedals)" in s
               for s in said), said


def test_an_11_s_pedal_gap_resynchronises_in_lockstep(opener, tmp_path):
    log = tmp_path / "gap.mcap"
    rep = run(opener, log, "--fault", "drop:VEH_Pedals@3-14", duration=16.0)
    assert_recovered(rep, log, 300, 1400)


@pytest.mark.slow
def test_a_60_s_pedal_gap_resynchronises_in_lockstep(opener, tmp_path):
    log = tmp_path / "gap.mcap"
    rep = run(opener, log, "--fault", "drop:VEH_Pedals@3-63", duration=65.0)
    assert_recovered(rep, log, 300, 6300)


@pytest.mark.slow
def test_an_11_s_pedal_gap_resynchronises_in_real_time(opener, tmp_path):
    log = tmp_path / "gap.mcap"
    rep = run(opener, log, "--fault", "drop:VEH_Pedals@2-13", duration=14.0, mode="realtime")
    # Each node counts ticks from its own start, and the ECU starts first: ~13 ticks ahead on an idle
    # machine, more beside a second job. Measured, not assumed: the ECU's tick when the recorder heard
    # the first pedal frame after the gap, against the plant's tick of that frame (1300).
    times = [t for _, t, _ in iter_messages(log, {"/can/VEH_Pedals"})]
    width, resumed = max((b - a, b) for a, b in itertools.pairwise(times))
    assert 10.5e9 < width < 11.5e9, width
    ecu_tick = next(json.loads(d)["tick"] for _, t, d in iter_messages(log, {STATE_TOPIC}) if t >= resumed)
    assert 0 <= ecu_tick - 1300 <= 100, ecu_tick
    assert_recovered(rep, log, 200, 1300, offset=ecu_tick - 1300, realtime=True)


def test_a_storm_of_this_runs_handshake_frames_mid_run_changes_nothing(opener, tmp_path, attack_free):
    """The attacker recorded the run's handshake and re-sends it, 8 frames a tick of each message for
    3 s in the middle of the run (4800 frames), on top of copying every REQUEST ten times."""
    log = tmp_path / "storm.mcap"
    rep = run(opener, log, "--fault", "replay:SIM_FvSync@12-15,per_tick=8", "--fault",
              "replay:EM_FvSync@12-15,per_tick=8", *copies(10)[:2])
    assert rep["attacker"]["injected"] >= 4800
    assert rep["plant_secoc"]["handshake_rejected"] >= 2400 and rep["ecu_secoc"]["handshake_rejected"] >= 2400
    assert_undisturbed(rep, log, attack_free)


def test_replayed_resync_hints_after_a_resync_start_no_other(opener, tmp_path):
    """After an 11 s pedal gap and its resync, the EM's earlier frames (its RESPONSE, its lost-sync
    hint) replayed 8 a tick for 3 s: the plant starts no third session."""
    log = tmp_path / "hints.mcap"
    rep = run(opener, log, "--fault", "drop:VEH_Pedals@3-14", "--fault", "replay:EM_FvSync@15-18,per_tick=8",
              duration=19.0)
    assert rep["attacker"]["injected"] >= 2400
    assert rep["plant_secoc"]["sessions"] == rep["ecu_secoc"]["sessions"] == 2
    assert rep["plant_secoc"]["handshake_rejected"] >= 2400
    m = modes(log)
    assert all(m[k] == int(EcuMode.NORMAL) for k in m if k >= 1450)
