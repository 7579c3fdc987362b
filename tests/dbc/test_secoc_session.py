"""The freshness-session handshake as a protocol under attack (dbc.secoc; docs/security.md,
"The handshake as a state machine"): every transition with copies, late copies, reorderings and
replays of an earlier run's frames; loss of freshness sync and the resynchronisation; the
RESYNC-hint and REQUEST storms a third node can send; what a refusal counts. Both nodes are
their real ``SecOC`` objects; the frames are the bytes that would go on the bus."""

from __future__ import annotations

import itertools
import os
import random
import re
import subprocess
import sys
from collections import deque
from pathlib import Path

import pytest

from dbc.bus.keys import DEV_KEYS_PATH, keys_for_bus, load_keys, session_pair
from dbc.codec import default_codec
from dbc.secoc import ACCEPT_WINDOW, CONFIRM, HINT_INTERVAL_S, LOST_SYNC_FRAMES, REQUEST, RESPONSE, RESYNC, KeyFileError, SecOC

CODEC = default_codec()
PEDALS = CODEC["VEH_Pedals"]
CMD = CODEC["EM_TorqueCmd"]
P = PEDALS.cycle_time_ms / 1000.0


def pedals(plant: SecOC, accel: float = 30.0) -> bytes:
    return plant.sign(PEDALS, PEDALS.encode({"accel_pedal_pct": accel, "brake_pedal_pct": 0.0}))


def cmd(ecu: SecOC, rear: float = 12.0) -> bytes:
    return ecu.sign(CMD, CMD.encode({"torque_cmd_rear_nm": rear}))


def traffic_works(plant: SecOC, ecu: SecOC) -> bool:
    return ecu.verify(PEDALS, pedals(plant)) is None and plant.verify(CMD, cmd(ecu)) is None


def run_handshake(plant: SecOC, ecu: SecOC, meddle=None) -> list[tuple[str, bytes]]:
    """The plant's REQUEST and whatever follows, delivered in bus order (FIFO); ``meddle(to, data)``
    returns frames a third node puts on the bus right behind each one, as (to, data). Returns the
    handshake frames in the order they went by (the attacker's recording)."""
    _, req = plant.start()
    q: deque = deque([("ecu", req, False)])
    seen = []
    while q:
        to, data, injected = q.popleft()
        if not injected:
            seen.append((to, data))
        node, other = (ecu, "plant") if to == "ecu" else (plant, "ecu")
        for _, out in node.on_sync(data):
            q.append((other, out, False))
        if meddle is not None and not injected:  # the third node acts on the nodes' frames, not its own
            q.extend((t, d, True) for t, d in meddle(to, data))
        assert len(seen) < 1000, "the handshake does not end"
    return seen


def deliver(plant: SecOC, ecu: SecOC, frames) -> None:
    """Frames of a third node, each to the side that takes that message; whatever the nodes answer
    goes on the bus too, until nothing more is said."""
    q = deque(frames)
    n = 0
    while q:
        to, data = q.popleft()
        node, other = (ecu, "plant") if to == "ecu" else (plant, "ecu")
        q.extend((other, out) for _, out in node.on_sync(data))
        n += 1
        assert n < 10000


def kind(data: bytes) -> int:
    return data[0]


def earlier_run() -> list[tuple[str, bytes]]:
    """An earlier run's handshake frames (same keys: the development set), as a recorder kept them,
    with an EM's session-less RESYNC hint and a lost-sync hint of that run."""
    plant, ecu = SecOC(CODEC, load_keys(), "plant"), SecOC(CODEC, load_keys(), "ecu")
    frames = run_handshake(plant, ecu)
    _, hint0 = SecOC(CODEC, load_keys(), "ecu").hint(0.0)
    for _ in range(ACCEPT_WINDOW + 300):
        pedals(plant)
    for i in range(LOST_SYNC_FRAMES):
        ecu.verify(PEDALS, pedals(plant), now=100.0 + i * P)
    _, hint1 = ecu.hint(100.0)
    return frames + [("plant", hint0), ("plant", hint1)]


OLD = earlier_run()


# -- setting a session up, with copies --------------------------------------------------------
@pytest.mark.parametrize("times", [1, 10])
@pytest.mark.parametrize("which", [REQUEST, RESPONSE, CONFIRM, "all"])
@pytest.mark.parametrize("when", ["right behind", "after the handshake"])
def test_copies_of_any_handshake_frame_leave_one_session_set_up(times, which, when):
    plant, ecu = SecOC(CODEC, load_keys(), "plant"), SecOC(CODEC, load_keys(), "ecu")
    late = []

    def copy(to, data):
        if which == "all" or kind(data) == which:
            if when == "right behind":
                return [(to, data)] * times
            late.extend([(to, data)] * times)
        return []

    run_handshake(plant, ecu, copy)
    deliver(plant, ecu, late)
    assert plant.session is not None and plant.session == ecu.session
    assert plant.sessions == ecu.sessions == 1 and not plant.starting
    assert traffic_works(plant, ecu)


def test_copies_never_make_the_ecu_answer_with_another_nonce():
    plant, ecu = SecOC(CODEC, load_keys(), "plant"), SecOC(CODEC, load_keys(), "ecu")
    _, req = plant.start()
    answers = {bytes(ecu.on_sync(req)[0][1]) for _ in range(50)}
    assert len(answers) == 1  # what broke the handshake: each copy used to overwrite the pending nonce


def test_the_plant_retransmits_the_same_request_while_its_attempt_is_outstanding():
    plant, ecu = SecOC(CODEC, load_keys(), "plant"), SecOC(CODEC, load_keys(), "ecu")
    _, r1 = plant.start()
    _, r2 = plant.start()
    assert r1 == r2
    ((_, resp),) = ecu.on_sync(r1)
    ((_, conf),) = plant.on_sync(resp)
    ecu.on_sync(conf)
    assert plant.session == ecu.session and plant.start()[1] != r1  # a new attempt: a new nonce


@pytest.mark.parametrize("order", list(itertools.permutations(range(len(OLD)))))
def test_an_earlier_runs_frames_in_any_order_disturb_neither_a_handshake_nor_the_session(order):
    plant, ecu = SecOC(CODEC, load_keys(), "plant"), SecOC(CODEC, load_keys(), "ecu")
    replay = [OLD[i] for i in order]
    done = []

    def inject(to, data):  # the earlier run's frames, one behind each genuine frame, then the rest
        return [replay[len(done)]] if len(done) < len(replay) and not done.append(1) else []

    run_handshake(plant, ecu, inject)
    deliver(plant, ecu, replay[len(done):])
    session = plant.session
    assert session is not None and session == ecu.session and traffic_works(plant, ecu)
    deliver(plant, ecu, replay * 3)          # and again, with the session in use
    assert plant.session == ecu.session == session and plant.sessions == ecu.sessions == 1
    assert traffic_works(plant, ecu)


def test_this_runs_own_frames_replayed_in_any_order_change_nothing_once_the_session_is_in_use():
    plant, ecu = SecOC(CODEC, load_keys(), "plant"), SecOC(CODEC, load_keys(), "ecu")
    frames = run_handshake(plant, ecu)
    session = plant.session
    assert traffic_works(plant, ecu)
    for perm in itertools.permutations(frames):
        deliver(plant, ecu, list(perm) * 10)
    assert plant.session == ecu.session == session and plant.sessions == ecu.sessions == 1
    assert traffic_works(plant, ecu)


def test_a_request_storm_cannot_push_the_genuine_request_out():
    """The EM keeps no table of answered REQUESTs (its answer is a function of the request and an
    epoch that turns at each session), so a thousand replayed REQUESTs between the genuine REQUEST
    and its CONFIRM change nothing."""
    plant, ecu = session_pair(CODEC)
    old_reqs = [d for to, d in OLD if kind(d) == REQUEST]
    _, req = plant.start()
    ((_, resp),) = ecu.on_sync(req)
    for _ in range(1000):
        for r in old_reqs:
            for _, answer in ecu.on_sync(r):
                assert plant.on_sync(answer) == []  # the plant wants no answer to a request it did not send
    ((_, conf),) = plant.on_sync(resp)
    ecu.on_sync(conf)
    assert plant.session == ecu.session and plant.sessions == ecu.sessions == 2 and traffic_works(plant, ecu)


def test_a_confirm_of_the_session_in_use_or_of_an_earlier_epoch_never_resets_the_counters():
    plant, ecu = SecOC(CODEC, load_keys(), "plant"), SecOC(CODEC, load_keys(), "ecu")
    frames = run_handshake(plant, ecu)
    (conf,) = [d for to, d in frames if kind(d) == CONFIRM]
    sent = [pedals(plant) for _ in range(5)]
    assert [ecu.verify(PEDALS, f) for f in sent] == [None] * 5
    assert ecu.on_sync(conf) == []
    # Had the copy reset the receiver, the frames already used would verify again.
    assert {ecu.verify(PEDALS, f) for f in sent} == {"stale"}


# -- losing freshness sync, and the way back ----------------------------------------------------
def gap(plant: SecOC, frames: int) -> None:
    for _ in range(frames):
        pedals(plant)  # sent, never received


@pytest.mark.parametrize("lost", [ACCEPT_WINDOW + 76, 6000])  # 11 s and 60 s of a 10 ms message
def test_a_gap_beyond_the_window_is_detected_and_resynchronised(lost):
    plant, ecu = session_pair(CODEC)
    assert ecu.verify(PEDALS, pedals(plant), now=1.0) is None
    gap(plant, lost)
    t = 1.0 + lost * P
    whys = [ecu.verify(PEDALS, pedals(plant), now=t + i * P) for i in range(LOST_SYNC_FRAMES)]
    assert whys == ["bad_mac"] * LOST_SYNC_FRAMES and ecu.lost_sync == "VEH_Pedals"
    _, hint = ecu.hint(t)
    assert hint[0] == RESYNC and ecu.hint(t) is None  # one hint, not one a frame
    ((_, req),) = plant.on_sync(hint, now=t)           # at once: the plant heard the EM all along
    ((_, resp),) = ecu.on_sync(req)
    ((_, conf),) = plant.on_sync(resp)
    ecu.on_sync(conf)
    assert plant.sessions == ecu.sessions == 2 and plant.resyncs == 1 and ecu.lost_sync_events == 1
    assert traffic_works(plant, ecu)


def test_a_gap_within_the_window_needs_no_resync():
    plant, ecu = session_pair(CODEC)
    ecu.verify(PEDALS, pedals(plant), now=0.0)
    gap(plant, 900)  # 9 s
    assert ecu.verify(PEDALS, pedals(plant), now=9.0) is None and ecu.lost_sync is None


@pytest.mark.parametrize("per_genuine", [1, 5, 20])
def test_forged_frames_beside_a_working_sender_never_count_as_lost_sync(per_genuine):
    # (2600 random forgeries in all: one verifies with a chance of 4 x 2600 / 2^24, 0.06 %.)
    plant, ecu = session_pair(CODEC)
    t = 0.0
    for _ in range(100):
        assert ecu.verify(PEDALS, pedals(plant), now=t) is None
        for _ in range(per_genuine):
            forged = PEDALS.encode({"accel_pedal_pct": 100.0})[:4] + os.urandom(4)
            assert ecu.verify(PEDALS, forged, now=t) == "bad_mac"
        t += P
    assert ecu.lost_sync is None and ecu.lost_sync_events == 0 and ecu.hint(t) is None


def test_a_babbler_far_faster_than_a_slow_sender_never_counts_as_lost_sync():
    """A slow lock-step (an emulated guest: a tick far longer than three periods of wall time) beside
    a babbler on the same id: many random forgeries between two genuine frames, every genuine frame
    three periods or more after the last. Failing frames in a row are no evidence then; only failing
    freshness bytes that count up are one sender's."""
    rng = random.Random(1)   # (random bytes make a counting run about once in 16,000: a fixed draw of 2000)
    plant, ecu = session_pair(CODEC)
    t = 0.0
    for _ in range(200):
        assert ecu.verify(PEDALS, pedals(plant), now=t) is None
        for i in range(10):
            forged = PEDALS.encode({"accel_pedal_pct": 100.0})[:4] + rng.randbytes(4)
            assert ecu.verify(PEDALS, forged, now=t + 4 * P + i * P) == "bad_mac"
        t += 20 * P
    assert ecu.lost_sync is None and ecu.lost_sync_events == 0 and ecu.hint(t) is None


def test_counting_up_forgeries_right_after_a_new_session_do_not_ask_for_the_next_one():
    """A forger who watches a session being set up and at once sends three frames with counting-up
    freshness bytes (no key: the MACs fail) must not make the ECU take them for a sender beyond the
    window: none of its receivers has verified a frame yet, and its silence counts from the
    session's start, not from never. (Found by an adversary review: every new session could be
    followed by the next, a resync storm one forger a session could keep up.)"""
    plant, ecu = SecOC(CODEC, load_keys(), "plant"), SecOC(CODEC, load_keys(), "ecu")
    t0 = 5.0
    _, request = plant.start()
    ((_, response),) = ecu.on_sync(request, t0)
    ((_, confirm),) = plant.on_sync(response, t0)
    ecu.on_sync(confirm, t0)
    assert ecu.session is not None
    for i in range(2 * LOST_SYNC_FRAMES):
        fv = (7 + i) & 0xFF
        forged = PEDALS.encode({"accel_pedal_pct": 100.0})[:4] + bytes((fv,)) + os.urandom(3)
        assert ecu.verify(PEDALS, forged, now=t0 + 0.001 * i) == "bad_mac"
    assert ecu.lost_sync is None and ecu.lost_sync_events == 0 and ecu.hint(t0 + 0.01) is None
    # and the genuine sender, still there, is taken at once
    assert ecu.verify(PEDALS, pedals(plant), now=t0 + 0.01) is None


@pytest.mark.parametrize("handshake_at", [0.0, 28_423.0, -5.0])
def test_a_sender_silent_from_the_session_start_beyond_the_window_is_found_whatever_the_handshakes_clock(
        handshake_at):
    """The ECU takes the handshake on its monotonic clock and verifies its inputs on its tick clock.
    A pedal sender unheard from the session's start for 10.3 s (beyond the window) must still count as
    lost sync after three frames: the silence is measured on the receiver's own clock (an adversary
    review found that comparing the two clocks switched the detection off: 0 of 6000 later pedal
    frames accepted, and no hint)."""
    plant, ecu = SecOC(CODEC, load_keys(), "plant"), SecOC(CODEC, load_keys(), "ecu")
    _, request = plant.start()
    ((_, response),) = ecu.on_sync(request, handshake_at)
    ((_, confirm),) = plant.on_sync(response, handshake_at)
    ecu.on_sync(confirm, handshake_at)
    gap(plant, ACCEPT_WINDOW + 6)              # sent, never heard
    t = (ACCEPT_WINDOW + 6) * P                # the tick clock: near 0 at the run's start
    whys = [ecu.verify(PEDALS, pedals(plant), now=t + i * P) for i in range(LOST_SYNC_FRAMES)]
    assert whys == ["bad_mac"] * LOST_SYNC_FRAMES and ecu.lost_sync == "VEH_Pedals" and ecu.lost_sync_events == 1


def test_a_sender_beyond_the_window_is_found_among_a_babblers_frames():
    plant, ecu = session_pair(CODEC)
    assert ecu.verify(PEDALS, pedals(plant), now=1.0) is None
    gap(plant, 2000)
    t = 21.0
    rng = random.Random(2)
    for _ in range(LOST_SYNC_FRAMES):
        # a forgery between the genuine (failing) frames breaks no run of theirs
        forged = PEDALS.encode({"accel_pedal_pct": 100.0})[:4] + rng.randbytes(4)
        ecu.verify(PEDALS, forged, now=t)
        assert ecu.lost_sync is None
        assert ecu.verify(PEDALS, pedals(plant), now=t) == "bad_mac"
        t += P
    assert ecu.lost_sync == "VEH_Pedals" and ecu.lost_sync_events == 1


def test_copies_and_forgeries_of_a_lost_sync_hint_start_one_attempt_at_most():
    plant, ecu = session_pair(CODEC)
    gap(plant, 2000)
    for i in range(LOST_SYNC_FRAMES):
        ecu.verify(PEDALS, pedals(plant), now=i * P + 20.0)
    _, hint = ecu.hint(20.0)
    ((_, req),) = plant.on_sync(hint, now=20.0)
    for _ in range(100):  # a hint storm: the same hint again, and forged ones
        assert plant.on_sync(hint, now=20.0) == []
        assert plant.on_sync(hint[:5] + os.urandom(3), now=20.0) == []
    assert plant.start()[1] == req  # the one attempt, unchanged
    ((_, resp),) = ecu.on_sync(req)
    ((_, conf),) = plant.on_sync(resp)
    ecu.on_sync(conf)
    assert plant.sessions == 2 and traffic_works(plant, ecu)
    for _ in range(100):  # the old session's hint, replayed into the new one
        assert plant.on_sync(hint, now=30.0) == []
    assert not plant.starting and plant.sessions == 2


def test_an_earlier_runs_hints_never_start_a_resync_of_a_working_session():
    plant, ecu = session_pair(CODEC)
    t = 5.0
    for _ in range(300):  # three seconds of a RESYNC storm from an earlier run's recording
        plant.verify(CMD, cmd(ecu), now=t)
        for _to, d in OLD:
            if kind(d) == RESYNC:
                assert plant.on_sync(d, now=t) == []
        t += 0.01
    assert not plant.starting and plant.sessions == 1 and traffic_works(plant, ecu)


def test_the_ecu_hints_at_most_every_hint_interval_however_often_it_loses_sync():
    plant, ecu = session_pair(CODEC)
    hints, t = 0, 0.0
    for _ in range(100):
        gap(plant, 1200)
        for _ in range(LOST_SYNC_FRAMES + 1):
            ecu.verify(PEDALS, pedals(plant), now=t)
            t += P
        hints += ecu.hint(t) is not None
        t += 0.01
    assert hints <= 100 * 0.05 / HINT_INTERVAL_S + 1


def test_the_plant_takes_the_ems_frames_signed_before_it_took_the_confirm():
    """The plant switches at the RESPONSE, the EM at the CONFIRM: EM frames signed in between are
    genuine frames of the old session (make before break); once the EM is heard in the new one,
    nothing of the old session verifies any more."""
    plant, ecu = session_pair(CODEC)
    _, req = plant.start()
    ((_, resp),) = ecu.on_sync(req)
    ((_, conf),) = plant.on_sync(resp)
    in_between = [cmd(ecu) for _ in range(3)]
    late = cmd(ecu)
    assert [plant.verify(CMD, f) for f in in_between] == [None] * 3
    ecu.on_sync(conf)
    assert plant.verify(CMD, cmd(ecu)) is None
    assert plant.verify(CMD, late) == "bad_mac"


def test_a_resync_does_not_let_the_old_sessions_frames_back_in_at_the_ecu():
    plant, ecu = session_pair(CODEC)
    unseen = [pedals(plant) for _ in range(5)]
    run_handshake(plant, ecu)
    assert {ecu.verify(PEDALS, f) for f in unseen} == {"bad_mac"}


# -- what a refusal counts ---------------------------------------------------------------------
def test_a_replay_from_further_back_than_any_window_is_stale_not_bad_mac():
    plant, ecu = session_pair(CODEC)
    first = [pedals(plant) for _ in range(10)]
    for f in first:
        assert ecu.verify(PEDALS, f) is None
    for _ in range(20000):  # 200 s of pedals later (the old code kept 4096 frames)
        assert ecu.verify(PEDALS, pedals(plant)) is None
    assert {ecu.verify(PEDALS, f) for f in first} == {"stale"}
    forged = first[3][:4] + bytes((first[3][4],)) + bytes(b ^ 0x5A for b in first[3][5:])
    assert ecu.verify(PEDALS, forged) == "bad_mac"
    altered = bytes((first[3][0] ^ 1,)) + first[3][1:]  # a copied MAC on other signals: not stale
    assert ecu.verify(PEDALS, altered) == "bad_mac"


# -- keys ----------------------------------------------------------------------------------------
HEX32 = re.compile(r"[0-9a-fA-F]{32}")


def key_file(tmp_path: Path, text: str, mode: int = 0o600) -> Path:
    p = tmp_path / "k.toml"
    p.write_text(text)
    p.chmod(mode)
    return p


def test_a_key_file_readable_by_group_or_others_is_refused_naming_its_mode(tmp_path):
    good = DEV_KEYS_PATH.read_text()
    for mode in (0o644, 0o666, 0o640, 0o604):
        with pytest.raises(KeyFileError, match=f"mode {mode:04o}: a key file must not be readable by group or "
                                               "others") as e:
            load_keys(key_file(tmp_path, good, mode))
        assert not HEX32.search(str(e.value))
    assert load_keys(key_file(tmp_path, good, 0o600)).keys
    assert load_keys(key_file(tmp_path, good, 0o400)).keys


def test_the_shipped_development_file_is_the_exception_on_virtual_buses_only():
    assert DEV_KEYS_PATH.stat().st_mode & 0o044  # as git checks it out
    assert keys_for_bus(DEV_KEYS_PATH, {"interface": "virtual", "channel": "x"}).development
    assert keys_for_bus(None, {"interface": "udp_multicast", "channel": "239.0.0.1"}).development
    with pytest.raises(KeyFileError, match="mode 0644"):
        keys_for_bus(DEV_KEYS_PATH, {"interface": "socketcan", "channel": "can0"})


def _swapped(text: str) -> str:
    return re.sub(r'^(\w+) = "([0-9a-f]{32})"$', r'\2 = "\1"', text, flags=re.M)


REFUSED = {
    "group-readable": (lambda t: t, 0o644),
    "world-writable": (lambda t: t, 0o666),
    "names and keys swapped": (_swapped, 0o600),
    "key at the top level": (lambda t: t.replace("[keys]\n", ""), 0o600),
    "a key as a table name": (lambda t: t.replace("[keys]", "[" + HEX32.search(t).group(0) + "]"), 0o600),
    "one digit short": (lambda t: re.sub(r'"([0-9a-f]{31})[0-9a-f]"', r'"\1"', t, count=1), 0o600),
    "a key with a bad digit": (lambda t: re.sub(r'"([0-9a-f]{31})[0-9a-f]"', r'"\1z"', t, count=1), 0o600),
    "a key as a number": (lambda t: re.sub(r'"([0-9a-f]{32})"', r'0x\1', t, count=1), 0o600),
    "broken TOML": (lambda t: t.replace(" = ", " == ", 1), 0o600),
}


@pytest.fixture(scope="module")
def real_keys(tmp_path_factory) -> Path:
    """A key file of fresh keys, made by ``opener keys new`` (in its own process)."""
    p = tmp_path_factory.mktemp("keys") / "real.toml"
    out = subprocess.run([sys.executable, "-m", "vehicle_sim.commands", "keys", "new", str(p)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and not HEX32.search(out.stdout + out.stderr), out.stderr
    return p


@pytest.mark.parametrize("case", sorted(REFUSED))
def test_no_refusal_of_a_key_file_shows_key_material(tmp_path, case, real_keys, capfd):
    from vehicle_sim.commands import main as opener

    change, mode = REFUSED[case]
    text = real_keys.read_text()
    secrets = set(HEX32.findall(text))
    assert len(secrets) == 5   # the four SecOC nodes and XCP (seed & key)
    p = key_file(tmp_path, change(text), mode)
    with pytest.raises(KeyFileError) as e:
        SecOC(CODEC, load_keys(p), "plant")
    assert "\n" not in str(e.value) and not secrets & set(HEX32.findall(str(e.value)))
    capfd.readouterr()
    assert opener(["run", "--embedded", "--cycle", "nedc", "--duration", "1", "--keys", str(p)]) == 2
    out = capfd.readouterr()
    every = out.out + out.err
    assert len(out.err.strip().splitlines()) == 1 and "Traceback" not in every, every
    assert not any(x in every.lower() for x in secrets) and not HEX32.search(every), every


def test_a_refusal_is_one_line_and_exit_2_in_a_process_of_its_own(tmp_path, real_keys):
    secrets = set(HEX32.findall(real_keys.read_text()))
    for text, mode in ((real_keys.read_text(), 0o644), (_swapped(real_keys.read_text()), 0o600)):
        p = key_file(tmp_path, text, mode)
        out = subprocess.run([sys.executable, "-m", "vehicle_sim.commands", "run", "--embedded", "--cycle", "nedc",
                              "--duration", "1", "--keys", str(p)], capture_output=True, text=True, timeout=60)
        assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr
        assert not any(x in out.stdout + out.stderr for x in secrets)


def test_opener_keys_new_writes_mode_0600_and_never_overwrites(real_keys, capfd):
    from vehicle_sim.commands import main as opener

    assert real_keys.stat().st_mode & 0o777 == 0o600
    before = real_keys.read_bytes()
    assert opener(["keys", "new", str(real_keys)]) == 2
    err = capfd.readouterr().err
    assert "never overwritten" in err and len(err.strip().splitlines()) == 1
    assert real_keys.read_bytes() == before
    keys = load_keys(real_keys)
    assert not keys.development and set(keys.keys) == {"SIM", "VEHICLE", "ESP", "EM", "XCP"}


def test_a_lost_hint_is_sent_again_while_the_receiver_stays_out_of_sync():
    plant, ecu = session_pair(CODEC)
    gap(plant, 2000)
    t, hints = 0.0, []
    for _ in range(100):  # one second of pedals that do not verify; the plant hears none of the hints
        ecu.verify(PEDALS, pedals(plant), now=t)
        h = ecu.hint(t)
        if h is not None:
            hints.append(h[1])
        t += P
    assert ecu.lost_sync_events == 1 and 1 / HINT_INTERVAL_S - 1 <= len(hints) <= 1 / HINT_INTERVAL_S + 1
    assert len(set(hints)) == len(hints)  # each numbered: a copy of one is never a later one
    ((_, req),) = plant.on_sync(hints[-1], now=t)
    ((_, resp),) = ecu.on_sync(req)
    ((_, conf),) = plant.on_sync(resp)
    ecu.on_sync(conf)
    assert traffic_works(plant, ecu)


def test_a_plant_receiver_that_loses_sync_starts_the_new_session_itself():
    plant, ecu = session_pair(CODEC)
    plant.verify(CMD, cmd(ecu), now=0.0)
    for _ in range(ACCEPT_WINDOW + 100):
        cmd(ecu)
    assert [plant.verify(CMD, cmd(ecu), now=11.0 + i * P) for i in range(LOST_SYNC_FRAMES)] == ["bad_mac"] * 3
    assert plant.resync_due() and not plant.resync_due()  # once
    _, req = plant.start()
    ((_, resp),) = ecu.on_sync(req)
    ((_, conf),) = plant.on_sync(resp)
    ecu.on_sync(conf)
    assert plant.resyncs == 1 and traffic_works(plant, ecu)


def test_a_secured_matrix_without_a_handshake_message_is_refused_in_one_line(tmp_path):
    """A DBC that authenticates frames but has no EM_FvSync (a user's edit): SecOC refuses it when
    the node starts, in one line, instead of failing with an AttributeError at its first session."""
    from dbc import DbcError
    from dbc.codec import load_codec

    text = (Path(__file__).resolve().parents[2] / "dbc" / "opener.dbc").read_text()
    lines = text.splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith("BO_ 25 EM_FvSync"))
    end = next(i for i in range(start + 1, len(lines)) if not lines[i].startswith(" SG_"))
    kept = [ln for i, ln in enumerate(lines) if not start <= i < end and " 25 " not in ln]
    f = tmp_path / "no_em_handshake.dbc"
    f.write_text("\n".join(kept) + "\n")
    codec = load_codec(f)
    assert codec.secured and not any(m.name == "EM_FvSync" for m in codec.messages)
    for side, whose in (("ecu", "the energy manager"), ("plant", "the energy manager")):
        with pytest.raises(DbcError) as e:
            SecOC(codec, load_keys(), side)
        assert whose in str(e.value) and "\n" not in str(e.value), str(e.value)
