"""The attack bench: a third node on the bus (vehicle_sim/bench/rig/attacker.py) runs each
attack for 10 s in the middle of a 35 s NEDC run (15 to 25 s), on python-can's virtual bus (the
embedded rig) and on udp_multicast between two processes in a private network namespace; over
SocketCAN vcan0 it runs in test_vcan.py. Every figure is read back from the run's MCAP log: the
attacker's count of what it injected and what each node rejected (its events on /rig/events), the
plant's rear torque per tick (INV_R_Status), the ECU's mode (/ecu/state), the ticks driven.

On the authenticated matrix all attacks share one run: each is told apart by the reason its frames
are rejected for (bad_mac, stale), or as foreign. The attack-free run they are held against is made
once, embedded: in lock-step the plant's torque at a tick depends on the frames, not on the
transport (a two-process run over udp_multicast matches it to the last bit). On the E2E-only matrix
(tests/data/opener_e2e_only.dbc) the same bench must see each attack work: it can fail.
"""

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest

from dbc.bus.faults import FaultError, attack_faults, node_faults, parse_fault
from dbc.bus.keys import session_pair
from dbc.codec import default_codec
from dbc.e2e import E2EReceiver
from firmware_py.core.signals import EcuMode
from tests.netns import NETNS, netns_ok
from vehicle_sim.bench.logs.mcap_reader import iter_messages
from vehicle_sim.bench.logs.mcap_schema import EVENT_TOPIC, STATE_TOPIC
from vehicle_sim.bench.rig.attacker import Attacker
from vehicle_sim.bench.rig.fault_matrix.judge import attack_events, rear_torque_by_tick, run_codec
from vehicle_sim.bench.rig.fault_matrix.run import baseline_run, run_scenario
from vehicle_sim.bench.rig.fault_matrix.scenarios import SCENARIOS, scenario

E2E_ONLY = str(Path(__file__).resolve().parents[1] / "data" / "opener_e2e_only.dbc")  # from any cwd
WINDOW = range(1500, 2500)       # the attacks' ticks: 15 to 25 s
LAST_TICK = 3500                 # 35 s of NEDC
ALL = scenario("attack: all at once (two processes)")
EMBEDDED = dataclasses.replace(ALL, name="attack: all at once (embedded)", processes=False)


def _failed(o) -> str:
    return "; ".join(f"{what}: {detail}" for what, ok, detail in o.checks if not ok)


@pytest.fixture(scope="module")
def baseline(tmp_path_factory):
    """The attack-free run every attack is held against (35 s of NEDC, embedded, lock-step)."""
    return baseline_run(ALL, tmp_path_factory.mktemp("attack-free"))


def _ecu_modes(log) -> dict[int, int]:
    out = {}
    for _, _, data in iter_messages(log, {STATE_TOPIC}):
        rec = json.loads(data)
        out[rec["tick"]] = rec["ecu_mode"]
    return out


def _events(log) -> list[str]:
    return [json.loads(d).get("event") for _, _, d in iter_messages(log, {EVENT_TOPIC})]


def assert_repelled(log, baseline_log, every_tick: bool = True, filtered: bool = False):
    """Everything asked of an attack on the authenticated matrix, read from the log alone.
    ``every_tick``: the attacker saw every tick of the window (one process: it is pumped before the
    ECU; a process of its own on a loaded machine may fall behind and miss some)."""
    attack, rejected = attack_events(log)
    by = {a["attack"]: a for a in attack["attacks"]}
    assert set(by) == set(ALL.faults)
    for a in by.values():  # each ran its 10 s, on the plant's ticks
        per_tick = 2 if a["kind"] == "replay" else 1
        if every_tick:
            assert (a["first_tick"], a["last_tick"], a["injected"]) == (WINDOW[0], WINDOW[-1], per_tick * len(WINDOW)), a
        else:
            assert WINDOW[0] <= a["first_tick"] <= a["last_tick"] <= WINDOW[-1] and a["injected"] > 0, a
    # 100 % rejected, each for its reason: what the receiver counted is exactly what was injected.
    inj = {k: sum(a["injected"] for a in by.values() if (a["kind"], a["message"], a["frame"]) == k)
           for k in {(a["kind"], a["message"], a["frame"]) for a in by.values()}}
    assert rejected["plant"]["EM_TorqueCmd"] == {"bad_mac": inj["spoof", "EM_TorqueCmd", "classic"],
                                                 "stale": inj["replay", "EM_TorqueCmd", "classic"]}
    assert rejected["ecu"]["VEH_Pedals"] == {"bad_mac": inj["spoof", "VEH_Pedals", "classic"]}
    assert rejected["ecu"]["SIM_Sync"] == {"bad_mac": inj["forge-stop", "SIM_Sync", "classic"]}
    other = sum(n for (_, _, frame), n in inj.items() if frame != "classic")
    # never read: two processes, each node behind its acceptance filters, count what gets through (at most
    # these); one process, on the embedded rig's unfiltered buses, every one (the ECU also the classic frames
    # it does not read)
    if filtered:
        assert rejected["plant_foreign"] <= other and rejected["ecu_foreign"] <= other
    else:
        assert rejected["plant_foreign"] == other and rejected["ecu_foreign"] >= other
    assert rejected["plant_foreign_syncs"] == inj["forge-stop", "SIM_Sync", "classic"]  # the plant saw them too
    assert not rejected["plant"].get("EM_Status") and set(rejected["ecu"]) == {"VEH_Pedals", "SIM_Sync"}
    # The plant's rear torque in the window as without the attack (within 1 Nm; lock-step: equal).
    got, ref = rear_torque_by_tick(log), rear_torque_by_tick(baseline_log)
    # udp_multicast may drop frames at the recorder in bursts (docs/rig.md; test_rig allows 2 %)
    seen = [k for k in WINDOW if k in got]
    assert len(seen) >= (len(WINDOW) if every_tick else 0.98 * len(WINDOW)), len(seen)
    dev = max(abs(got[k] - ref[k]) for k in seen)
    assert dev <= 1.0, f"rear torque {dev:.2f} Nm off the attack-free run"
    assert max(abs(ref[k]) for k in WINDOW) > 5.0  # there was torque to disturb
    # The forged STOPs did not end the run: it drove to its last tick, the ECU NORMAL throughout.
    # (The ECU's states reach the log without the bus: in-process, or on its stdout.)
    modes = _ecu_modes(log)
    assert max(modes) == LAST_TICK and "run-stopped" not in _events(log)
    assert {modes[k] for k in range(WINDOW[0], LAST_TICK + 1)} == {int(EcuMode.NORMAL)}


def test_every_attack_is_rejected_in_one_process(tmp_path, baseline):
    o = run_scenario(EMBEDDED, None, tmp_path, baseline=baseline)
    assert o.passed, _failed(o)
    assert_repelled(o.log, baseline)
    assert o.report["attacker"]["injected"] == 8 * len(WINDOW)  # the run's report says it too


@pytest.mark.skipif(not netns_ok(), reason="needs root, unshare, ip and msgpack for udp_multicast in a private network namespace")
def test_every_attack_is_rejected_between_two_processes_over_udp_multicast(tmp_path, baseline, root):
    """The attacker a third process with its own udp_multicast socket, racing the ECU's process
    (no datagram leaves the test's own network namespace)."""
    cmd = ["unshare", "-n", "sh", "-c", NETNS, "sh", sys.executable, str(root / "scripts" / "fault_matrix.py"),
           "-i", "udp_multicast", "-c", "239.74.163.2", "--only", ALL.name, "--baseline", str(baseline),
           "--workdir", str(tmp_path), "--json"]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=root)
    assert "Traceback" not in p.stderr and p.stdout.strip(), p.stderr
    [o] = json.loads(p.stdout)
    assert o["two_process"] and o["passed"], [c for c in o["checks"] if not c["ok"]]
    assert_repelled(o["log"], baseline, every_tick=False, filtered=True)


# -- the same bench on the E2E-only matrix: the attacks as they were found ---------------------
def _before(name: str, faults: tuple[str, ...], tmp_path, baseline, ack_timeout: float = 2.0):
    sc = dataclasses.replace(scenario(name), faults=faults, duration_s=20.0)
    return run_scenario(sc, None, tmp_path, ack_timeout, dbc=E2E_ONLY, baseline=baseline)


def test_the_bench_sees_spoofed_commands_drive_the_rear_motor_on_the_e2e_only_matrix(tmp_path, baseline):
    o = _before("attack: torque commands spoofed 10 s", ("spoof:EM_TorqueCmd@15-17",), tmp_path, baseline)
    assert not o.passed
    failed = {what for what, ok, _ in o.checks if not ok}
    assert "rear torque within 1 Nm of the attack-free run" in failed
    assert "plant rejected every injected EM_TorqueCmd (200)" in failed
    # Taken: the real commands were dropped behind the forged ones (the next counter, a valid CRC),
    # and the rear motor went to its envelope with the ECU in NORMAL.
    assert o.node_rejected["plant"]["EM_TorqueCmd"] == {"counter_repeat": 200}
    assert o.torque_deviation_nm > 150.0 and o.worst_mode == int(EcuMode.NORMAL)
    rear = rear_torque_by_tick(o.log, run_codec(E2E_ONLY))
    assert max(rear[k] for k in range(1500, 1700)) > 200.0


def test_the_bench_sees_replayed_commands_taken_on_the_e2e_only_matrix(tmp_path, baseline):
    o = _before("attack: torque commands replayed 10 s", ("replay:EM_TorqueCmd@15-17",), tmp_path, baseline)
    assert not o.passed
    assert o.torque_deviation_nm > 50.0, o.torque_deviation_nm
    # Nothing the receiver counted is the 'stale' or 'bad_mac' that would say "not authentic".
    assert not {"stale", "bad_mac"} & set(o.node_rejected["plant"]["EM_TorqueCmd"]), o.node_rejected


@pytest.mark.parametrize("attack", ["spoof:VEH_Pedals@15-17", "replay:VEH_Pedals@15-17"])
def test_forged_pedals_on_the_e2e_only_matrix_are_a_loss_of_the_pedals_not_a_takeover(tmp_path, baseline, attack):
    """A forger that knows the matrix (spoof: the next counter, a valid CRC, 100 % pedal, one frame a
    tick; replay: the pedals it recorded, two a tick). On arrival the ECU took them and dropped the
    real ones (spoof: 198.55 Nm off the attack-free run with the ECU NORMAL; replay: up to 116 Nm).
    Judged per tick, two different frames that pass the CRC are a conflict: none is taken, the
    pedals time out, and the ECU goes to its safe stop - still a failed run (E2E cannot say which
    frame is real), but no forged pedal ever moves the torque up."""
    o = _before("attack: pedals forged at 100 % 10 s", (attack,), tmp_path, baseline)
    assert not o.passed
    rej = o.node_rejected["ecu"]["VEH_Pedals"]
    assert rej.get("conflict", 0) >= 200 and "timeout" in rej and not {"stale", "bad_mac"} & set(rej), rej
    assert o.worst_mode == int(EcuMode.SAFE_STOP)
    ecu, base = _ecu_modes(o.log), _ecu_modes(baseline)
    assert all(ecu[k] == base[k] for k in range(1, 1500))   # the same run up to the attack
    rear, rear0 = rear_torque_by_tick(o.log, run_codec(E2E_ONLY)), rear_torque_by_tick(baseline)
    # the rear torque never goes above the attack-free run's: the safe stop ramps it down, no forged 100 % pedal
    assert all(k in rear and k in rear0 for k in range(1500, 1700))
    assert all(rear[k] <= max(rear0[k], 0.0) + 1.0 for k in range(1500, 1700))


def test_the_bench_sees_one_forged_stop_end_the_run_on_the_e2e_only_matrix(tmp_path, baseline):
    o = _before("attack: forged STOP every tick 10 s", ("forge-stop@15",), tmp_path, baseline, ack_timeout=0.5)
    assert [a["injected"] for a in o.attack["attacks"]] == [1]  # one frame
    assert not o.completed and "SIM_Sync frames this plant did not send" in o.stop_reason, o.stop_reason
    assert "run completed" in {what for what, ok, _ in o.checks if not ok}


# -- the attacker without a run ----------------------------------------------------------------
class _Bus:
    def __init__(self):
        self.sent = []

    def send(self, msg, timeout=None):
        self.sent.append(msg)


def _sync(codec, tick, secoc=None):
    import can

    from dbc.lockstep import sync_data
    return can.Message(arbitration_id=codec["SIM_Sync"].frame_id, data=sync_data(codec, tick, 0, secoc),
                       is_extended_id=False)


def test_the_attacker_forges_what_an_e2e_receiver_takes():
    """A capable attacker: its frame passes every E2E check, so the real one behind it is the repeat."""
    import can

    codec = run_codec(E2E_ONLY)
    cmd = codec["EM_TorqueCmd"]
    rx = E2EReceiver(cmd)
    real = cmd.encode({"torque_cmd_rear_nm": 12.0}, 7)
    assert rx.check(real) is None
    bus = _Bus()
    att = Attacker(codec, bus, [parse_fault("spoof:EM_TorqueCmd@1-2", codec)])
    att.handle(can.Message(arbitration_id=cmd.frame_id, data=real, is_extended_id=False))
    att.handle(_sync(codec, 100))
    [forged] = bus.sent
    assert rx.check(bytes(forged.data)) is None and cmd.decode(bytes(forged.data))["torque_cmd_rear_nm"] == 210.0
    assert rx.check(cmd.encode({"torque_cmd_rear_nm": 12.0}, 8)) == "counter_repeat"


def test_the_attackers_frames_fail_authentication_for_their_reasons():
    """Secured: a spoof (the next freshness byte, a copied MAC) is a bad MAC, a replay of frames it
    recorded is stale - and neither disturbs the authentic frames after it."""
    import can

    codec = default_codec()
    cmd = codec["EM_TorqueCmd"]
    plant, ecu = session_pair(codec)
    bus = _Bus()
    att = Attacker(codec, bus, [parse_fault("replay:EM_TorqueCmd@1-3", codec), parse_fault("spoof:EM_TorqueCmd@1-3", codec)])
    why: dict[str, list] = {"spoof": [], "replay": []}
    first_replayed = None
    for k in range(150):  # 1.5 s: the ECU's command of tick k-1, then the plant's SIM_Sync(k)
        data = ecu.sign(cmd, cmd.encode({"torque_cmd_rear_nm": 10.0 + 0.1 * k}))
        att.handle(can.Message(arbitration_id=cmd.frame_id, data=data, is_extended_id=False))
        assert plant.verify(cmd, data) is None, k
        if k == 0:
            first_replayed = data
        n = len(bus.sent)
        att.handle(_sync(codec, k, plant))
        for m in bus.sent[n:]:
            forged = cmd.decode(bytes(m.data))["torque_cmd_rear_nm"] == 210.0
            why["spoof" if forged else "replay"].append(plant.verify(cmd, bytes(m.data)))
    assert len(why["spoof"]) == 50 and set(why["spoof"]) == {"bad_mac"}
    assert len(why["replay"]) == 100 and set(why["replay"]) == {"stale"}
    assert bytes(bus.sent[0].data) == first_replayed  # replays begin with the oldest frame recorded


# -- the attacks on the command line ------------------------------------------------------------
def test_attack_specs():
    codec = default_codec()
    f = parse_fault("spoof:EM_TorqueCmd@15-25,frame=fd,value=150", codec)
    assert (f.kind, f.target, f.start_s, f.end_s, f.params) == ("spoof", "EM_TorqueCmd", 15.0, 25.0,
                                                                {"frame": "fd", "value": 150.0})
    assert parse_fault("replay:EM_TorqueCmd@15-25,per_tick=2", codec).params == {"per_tick": 2.0}
    stop = parse_fault("forge-stop@25", codec)
    assert stop.kind == "forge-stop" and stop.target == ""
    # The attacks are the third node's: neither node of the rig applies them to what it sends.
    assert attack_faults([f, stop, parse_fault("drop:VEH_Pedals@1")]) == [f, stop]
    assert [x.kind for x in node_faults([f, stop, parse_fault("drop:VEH_Pedals@1")])] == ["drop"]
    assert all(s.attacks for s in SCENARIOS if s.name.startswith("attack:"))


@pytest.mark.parametrize("spec,says", [
    ("spoof@15", "spoof needs a message"),
    ("spoof:NOPE@15", "no message 'NOPE'"),
    ("spoof:EM_TorqueCmd@15,frame=can", "frame=can is not one of classic, extended, error, fd"),
    ("replay:EM_TorqueCmd@15,per_tick=9", "per_tick=9 is out of range"),
    ("replay:EM_TorqueCmd@15,value=3", "replay has no parameter 'value'"),
    ("forge-stop:SIM_Sync@15", "forge-stop takes no target"),
    ("forge-stop@25-20", "not after the start"),
])
def test_bad_attack_specs_are_one_line_errors(spec, says, opener, one_line_error):
    with pytest.raises(FaultError):
        parse_fault(spec, default_codec())
    p = opener("run", "--embedded", "--cycle", "nedc", "--fault", spec, timeout=60)
    assert p.returncode == 2
    one_line_error(p, says)


def test_a_bad_attack_in_a_scenario_file_is_one_line(tmp_path, opener, one_line_error):
    f = tmp_path / "attack.toml"
    f.write_text('[[fault]]\nkind = "spoof"\ntarget = "EM_TorqueCmd"\nframe = 29\n')
    p = opener("run", "--embedded", "--cycle", "nedc", "--scenario", str(f), timeout=60)
    assert p.returncode == 2
    one_line_error(p, "frame=29 is not one of")
