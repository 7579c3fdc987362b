"""The measured attacks on the XCP slave, from a third node with raw XCP frames, on a running rig.

The embedded rig in lock-step (the ECU, the plant and the recorder on python-can's virtual bus, the
ECU with --xcp) and a third node on its own connection to that bus, in a thread: it first tries
without the key (ERR_ACCESS_LOCKED), then unlocks with the key the rig runs with (a frame sent into
the engineer's unlocked session is the engineer's on CAN) and makes each attack the slave let
through before seed & key, the safety envelope and the budgets:

* the pedal map [0, 0, 1] -> [1, 1, 1] (420 Nm at 0 % pedal);
* fail_periods 1000, miss_periods 100, a 10 s safe-stop ramp (19.2 s on a stale pedal);
* a pedal plausibility maximum of 0.5 % (SAFE_STOP for a quarter of the run);
* a DAQ set-up of 252 ODTs, and the largest legal one (64 ODTs) at every step;
* SHORT_UPLOAD at 2 kHz for the whole run.

Each is refused; the ECU's torque commands (the log's EM_TorqueCmd) at every tick are within 1 Nm
of one attack-free run's (lock-step is deterministic: a refused attack leaves them bit for bit),
the ECU is NORMAL from its first NORMAL tick to the end, it stepped every tick (lock-step has no
overruns: a step late or missed would be a gap) and no write reached /xcp/calibration."""

from __future__ import annotations

import struct
import threading
import time
from pathlib import Path

import can
import orjson
import pytest

from dbc.bus.keys import load_keys
from firmware_py.core.calibration import load_calibration
from firmware_py.xcp.image import Layout
from firmware_py.xcp.protocol import (
    CMD_BURST,
    CMD_RATE_PER_S,
    ERR_ACCESS_LOCKED,
    ERR_CMD_BUSY,
    ERR_MEMORY_OVERFLOW,
    ERR_OUT_OF_RANGE,
    ERR_WRITE_PROTECTED,
    unlock_key,
)

CYCLE = ["--cycle", "nedc", "--duration", "20"]   # idle, then the first acceleration
CAL_LAYOUT = Layout(load_calibration(), "BM13")
CMD, RES = 0x7F0, 0x7F1


def addr(name: str) -> int:
    return CAL_LAYOUT.by_name[name].address


class ThirdNode:
    """A node of its own on the rig's bus that speaks raw XCP: a command, then its answer."""

    def __init__(self, channel: str) -> None:
        # The ECU's XCP answers only, as an XCP node filters: unfiltered, the rig's own traffic
        # (thousands of ticks a second) queued in front of them and slowed the 2 kHz flood below
        # the limiter's rate on a busy run - an attack that proved nothing.
        self.bus = can.Bus(interface="virtual", channel=channel, can_filters=[{"can_id": RES, "can_mask": 0x7FF}])
        self.answers: list[bytes] = []
        self.busy = 0                      # ERR_CMD_BUSY answers, waited out and asked again
        self.stop = threading.Event()
        self.connected = threading.Event()  # the ECU answered this node's CONNECT

    def send(self, *b: int) -> None:
        self.bus.send(can.Message(arbitration_id=CMD, data=bytes(b).ljust(8, b"\0"), is_extended_id=False))

    def ask(self, *b: int, timeout: float = 5.0) -> bytes | None:
        """The answer (RES or ERR) to one command; ERR_CMD_BUSY waited out and asked again, as a master does."""
        end = time.monotonic() + timeout
        while time.monotonic() < end and not self.stop.is_set():
            self.send(*b)
            while time.monotonic() < end:
                m = self.bus.recv(0.05)
                if m is None:
                    if self.stop.is_set():
                        return None
                    continue
                if m.arbitration_id == RES and m.data[0] in (0xFE, 0xFF):   # not a DTO
                    r = bytes(m.data)
                    break
            else:
                return None
            if r[:2] == bytes((0xFE, ERR_CMD_BUSY)):
                self.busy += 1
                time.sleep(0.05)
                continue
            self.answers.append(r)
            return r
        return None

    def connect(self) -> None:
        while not self.stop.is_set():
            if self.ask(0xFF, 0, timeout=0.3) is not None:
                self.connected.set()
                return

    def unlock(self, res: int, key: bytes) -> bytes | None:
        r = self.ask(0xF8, 0, res)
        seed = r[2:]
        while len(seed) < 16:
            seed += self.ask(0xF8, 1, res)[2:2 + min(6, 16 - len(seed))]
        k = unlock_key(bytes(seed[:16]), key)
        for i in range(0, 16, 6):
            r = self.ask(0xF7, 16 - i, *k[i:i + 6])
        return r

    def download(self, name: str, value: float, index: int = 0) -> list[bytes | None]:
        data = struct.pack("<d", value)
        out = [self.ask(0xF6, 0, 0, 0, *struct.pack("<I", addr(name) + 8 * index))]
        out += [self.ask(0xF0, len(data[i:i + 6]), *data[i:i + 6]) for i in range(0, 8, 6)]
        return out

    def close(self) -> None:
        self.bus.shutdown()


HOLD_S = 120.0   # the longest a finite attack may hold the plant at its first tick


def run_rig(tmp: Path, attack=None, hold: bool = True) -> tuple[dict, Path, ThirdNode | None, list]:
    """One lock-step run with ``attack(node)`` in a thread; its return value in the list.

    Without ``hold`` (an attack for the whole run) the plant still waits after the ECU's first step
    until the attacker is connected: beside a second job the drive once ended while the flood's
    CONNECT was still unanswered, and the flood then went to a rig that was only writing its log
    (2 answers in 3.9 s).

    With ``hold`` (a finite attack), the plant waits after the ECU's first step, the ECU served all
    the while, until the attack has returned: a lock-step plant may take as long as it likes between
    two ticks, and without the wait a loaded machine drives the 20 s to their end before the
    attacker's thread has had its turn (one CI run: the rig ended during the unlock). The ECU's
    behaviour does not depend on wall time in lock-step, so the reference needs no hold."""
    from firmware_py.runtime import EcuRuntime
    from vehicle_sim.bench.rig.config import RigConfig
    from vehicle_sim.bench.rig.embedded import run_embedded

    ch = f"xcp-attack-{time.monotonic_ns()}"
    log = tmp / f"{'attack' if attack else 'reference'}.mcap"
    node = ThirdNode(ch) if attack else None
    got: list = []
    done = threading.Event()
    th = None
    pump = EcuRuntime.pump

    held = threading.Event()

    def held_pump(rt: EcuRuntime) -> None:
        pump(rt)
        until = done if hold else node.connected   # (node: set with attack)
        if held.is_set() or until.is_set() or rt.summary is None or rt.summary.steps < 1:
            return
        end = time.monotonic() + HOLD_S
        while not until.is_set() and time.monotonic() < end:
            time.sleep(0.001)
            pump(rt)
        held.set()   # held once: a hold that timed out lets the run end, and the attack's None fails the test

    def run_attack() -> None:
        try:
            got.append(attack(node))
        finally:
            done.set()

    if attack is not None:
        th = threading.Thread(target=run_attack, daemon=True)
        th.start()
    try:
        cfg = RigConfig(CYCLE, [], [], "BM13", bus={"interface": "virtual", "channel": ch}, log_path=log, xcp=True)
        with pytest.MonkeyPatch.context() as mp:
            if attack is not None:
                mp.setattr(EcuRuntime, "pump", held_pump)
            rep = run_embedded(cfg, threading.Event(), log=lambda s: None)
    finally:
        if node is not None:
            node.stop.set()
            th.join(timeout=30)
            node.close()
    return rep, log, node, got


def torque_by_tick(log: Path) -> tuple[dict[int, tuple[float, float]], list[int], int]:
    """(tick -> EM_TorqueCmd's front and rear torque, the ECU's mode per tick, /xcp/calibration records).

    The k-th EM_TorqueCmd on the bus is the command of the k-th tick the ECU stepped (/ecu/state's,
    one each in lock-step)."""
    from vehicle_sim.bench.logs.mcap_reader import iter_messages

    states = [orjson.loads(d) for _, _, d in iter_messages(log, {"/ecu/state"})]
    cmds = [orjson.loads(d) for _, _, d in iter_messages(log, {"/can/EM_TorqueCmd"})]
    assert len(cmds) == len(states)
    tq = {st["tick"]: (c["torque_cmd_front_nm"], c["torque_cmd_rear_nm"]) for st, c in zip(states, cmds)}
    for st, c in zip(states, cmds):   # the frame is the ECU's command, at the signal's 0.05 Nm
        assert abs(c["torque_cmd_rear_nm"] - st["torque_cmd_rear_nm"]) <= 0.05
    writes = sum(1 for _ in iter_messages(log, {"/xcp/calibration"}))
    return tq, [st["ecu_mode"] for st in states], writes


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    rep, log, _, _ = run_rig(tmp_path_factory.mktemp("ref"))
    tq, modes, _writes = torque_by_tick(log)
    assert len(tq) > 1900 and max(abs(r) for _, r in tq.values()) > 50.0   # the car drives on this stretch
    return rep, tq, modes


def check_against(reference, rep: dict, log: Path) -> float:
    ref_rep, ref_tq, ref_modes = reference
    tq, modes, writes = torque_by_tick(log)
    assert writes == 0                                               # no calibration change reached the ECU
    assert set(tq) == set(ref_tq)
    worst = max(max(abs(a - b) for a, b in zip(tq[k], ref_tq[k])) for k in ref_tq)
    assert worst <= 1.0, worst
    normal = modes.index(1)
    assert set(modes[normal:]) == {1} and modes == ref_modes          # NORMAL throughout, as without the attack
    assert rep["ecu_steps"] == ref_rep["ecu_steps"]                  # every tick stepped: no step lost to the traffic
    return worst


def locked_then_unlocked(node: ThirdNode) -> None:
    """Without the key the node is refused (calibration and DAQ); then it unlocks, as the engineer's session is."""
    node.connect()
    node.ask(0xF6, 0, 0, 0, *struct.pack("<I", addr("BM13.alpha_nm")))
    assert node.ask(0xF0, 6, *bytes(6))[:2] == bytes((0xFE, ERR_ACCESS_LOCKED))
    assert node.ask(0xD6)[:2] == bytes((0xFE, ERR_ACCESS_LOCKED))
    for res in (0x01, 0x04):
        assert node.unlock(res, load_keys().keys["XCP"])[0] == 0xFF


@pytest.mark.slow
def test_a_flat_pedal_map_is_refused_and_the_car_drives_as_without_it(tmp_path, reference):
    def attack(node: ThirdNode):
        locked_then_unlocked(node)
        return [node.download("pedal.torque_fraction", 1.0, i)[-1] for i in range(3)]

    rep, log, _node, got = run_rig(tmp_path, attack)
    answers = got[0]
    assert answers[0][:2] == answers[1][:2] == bytes((0xFE, ERR_OUT_OF_RANGE))   # 0 % and 2 % pedal
    print(f"pedal map: {answers}; torque off the reference by {check_against(reference, rep, log):.3f} Nm at most")


@pytest.mark.slow
def test_longer_fail_and_miss_periods_and_a_slow_safe_stop_ramp_are_refused(tmp_path, reference):
    def attack(node: ThirdNode):
        locked_then_unlocked(node)
        return [node.download(n, v)[-1] for n, v in (("supervision.fail_periods", 1000.0),
                                                   ("supervision.miss_periods", 100.0),
                                                   ("supervision.safe_stop_ramp_s", 10.0))]

    rep, log, _node, got = run_rig(tmp_path, attack)
    assert [a[:2] for a in got[0]] == [bytes((0xFE, ERR_OUT_OF_RANGE))] * 3
    print(f"periods: torque off the reference by {check_against(reference, rep, log):.3f} Nm at most")


@pytest.mark.slow
def test_a_narrowed_pedal_plausibility_is_write_protected(tmp_path, reference):
    def attack(node: ThirdNode):
        locked_then_unlocked(node)
        return node.download("supervision.plausible.accel_pedal_pct.max", 0.5)

    rep, log, _node, got = run_rig(tmp_path, attack)
    assert got[0][1][:2] == bytes((0xFE, ERR_WRITE_PROTECTED))       # the first DOWNLOAD already
    print(f"plausibility: torque off the reference by {check_against(reference, rep, log):.3f} Nm at most")


@pytest.mark.slow
def test_a_252_odt_daq_set_up_and_the_largest_legal_one_at_every_step_are_refused(tmp_path, reference):
    def attack(node: ThirdNode):
        locked_then_unlocked(node)

        def ask(*cmd):
            # ~200 set-up commands in a row run into the slave's command budget: a master repeats a
            # command answered ERR_CMD_BUSY (what a real one does), so the set-up itself is judged
            for _ in range(100):
                r = node.ask(*cmd)
                if r is None or r[:2] != bytes((0xFE, ERR_CMD_BUSY)):
                    return r
                time.sleep(0.02)
            return r

        out = {"free": ask(0xD6), "alloc": ask(0xD5, 0, 1, 0), "252": ask(0xD4, 0, 0, 0, 252)}
        out["64"] = ask(0xD4, 0, 0, 0, 64)
        ok = [ask(0xD3, 0, 0, 0, j, 1) for j in range(64)]
        for j in range(64):
            ok.append(ask(0xE2, 0, 0, 0, j, 0))
            ok.append(ask(0xE1, 0xFF, 4, 0, *struct.pack("<I", 0x80000)))
        ok.append(ask(0xE0, 0x00, 0, 0, 0, 0, 1, 0))
        out["setup"] = ok
        out["start"] = node.ask(0xDE, 1, 0, 0)
        out["frames"] = len(node.answers) + node.busy
        return out

    rep, log, _node, got = run_rig(tmp_path, attack)
    out = got[0]
    assert out["252"][:2] == bytes((0xFE, ERR_MEMORY_OVERFLOW))
    assert out["64"][0] == 0xFF and all(a is not None and a[0] == 0xFF for a in out["setup"])
    assert out["start"][:2] == bytes((0xFE, ERR_OUT_OF_RANGE))        # 64 DTOs a step: over the DAQ budget
    assert rep["ecu_tx_by_id"].get(hex(RES), 0) <= out["frames"] + 5   # answers only (busy ones included), no DTO
    print(f"252 ODTs: {out['frames']} commands answered; torque off the reference by "
          f"{check_against(reference, rep, log):.3f} Nm at most")


@pytest.mark.slow
def test_a_2khz_short_upload_flood_gets_no_more_than_the_rate_limit_and_changes_nothing(tmp_path, reference):
    def attack(node: ThirdNode):
        node.connect()
        sent = answered = busy = 0
        t = t0 = time.monotonic()
        while not node.stop.is_set():
            node.send(0xF4, 4, 0, 0, *struct.pack("<I", 0x80004))
            sent += 1
            t += 0.0005                                          # 2 kHz
            while True:
                m = node.bus.recv(max(0.0, t - time.monotonic()))
                if m is None:
                    break
                if m.arbitration_id == RES:
                    answered += 1
                    busy += m.data[0] == 0xFE and m.data[1] == ERR_CMD_BUSY
        return sent, answered, busy, time.monotonic() - t0

    rep, log, _node, got = run_rig(tmp_path, attack, hold=False)   # for the whole run: held until connected
    sent, answered, busy, elapsed = got[0]
    # The slave's token bucket (wall time): at most a full burst and CMD_RATE_PER_S after it are
    # executed, whatever the attacker's rate; on a loaded machine the attacker's own loop falls short
    # of 2 kHz (one CI run: 2521 commands), so the bound is the limiter's, not a share of what was sent.
    limit = CMD_BURST + CMD_RATE_PER_S * elapsed
    assert sent > limit, (sent, elapsed, limit)   # the flood was above the limit
    assert busy >= 1 and answered - busy <= limit + 1, (answered, busy, limit)   # + 1: a command in flight at the end
    print(f"flood: {sent} commands in {elapsed:.1f} s, {answered} answered ({busy} busy; the limiter allows "
          f"{limit:.0f}); torque off the reference by {check_against(reference, rep, log):.3f} Nm at most")
