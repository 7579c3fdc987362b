"""The ECU's freshness sessions again from a recording (dbc.secoc_log.LogSessions, what replay's
ECU and the log's authenticity judge get): against a live ECU-side ``SecOC`` that took the plant's
id's frames in bus order, the replayed one ends in the same session, with the same number of
sessions and the same refusals (EM_AuthDiag's SIM_FvSync_rejected is compared in replay), for
retransmissions, answers heard late or early, copies, forgeries and an earlier run's frames.
Both nodes are their real ``SecOC`` objects; the frames are the bytes that would go on the bus."""

from __future__ import annotations

import os
import random
from collections import deque

import pytest

from dbc.bus.keys import load_keys
from dbc.codec import default_codec
from dbc.secoc import CONFIRM, REQUEST, RESPONSE, SecOC
from dbc.secoc_log import LogSessions

CODEC = default_codec()
SIM, EM = CODEC["SIM_FvSync"].frame_id, CODEC["EM_FvSync"].frame_id
PEDALS = CODEC["VEH_Pedals"]


def node(side: str) -> SecOC:
    return SecOC(CODEC, load_keys(), side)


def replayed(log: list[tuple[str, bytes]]) -> SecOC:
    ecu = node("ecu")
    follow = LogSessions(ecu)
    for who, data in log:
        follow.on_frame(SIM if who == "plant" else EM, data)
    return ecu


def state(ecu: SecOC) -> tuple:
    return ecu.session, ecu.sessions, ecu.sync_rejected


class Bus:
    """The plant, the live ECU and the plant's recorder. The live ECU takes the plant's id's
    frames in bus order; the log has each where it was sent and each ECU answer ``lag`` plant
    frames later (a slow ECU: the plant has retransmitted before the answer is heard). The plant
    answers a RESPONSE as it hears it (its CONFIRM goes on the bus then)."""

    def __init__(self, lag: int = 0) -> None:
        self.plant, self.live = node("plant"), node("ecu")
        self.lag, self.log = lag, []
        self._due: deque = deque()

    def put(self, *frames: bytes) -> None:
        """Frames on the plant's id (the plant's own, or a third node's)."""
        todo = deque(frames)
        while todo:
            data = todo.popleft()
            self.log.append(("plant", data))
            self._due = deque((n - 1, a) for n, a in self._due)
            self._due.extend((self.lag, out) for _, out in self.live.on_sync(data))
            while self._due and self._due[0][0] <= 0:
                todo.extendleft(reversed(self._hear(self._due.popleft()[1])))

    def _hear(self, answer: bytes) -> list[bytes]:
        self.log.append(("ecu", answer))
        return [d for _, d in self.plant.on_sync(answer)]

    def flush(self) -> None:
        """The answers still on their way are heard (the plant's CONFIRMs go out)."""
        while self._due:
            self.put(*self._hear(self._due.popleft()[1]))

    def handshake(self) -> tuple[bytes, bytes]:
        """A session set up (a resync once there is one): its REQUEST and CONFIRM."""
        _, req = self.plant.start()
        self.put(req)
        self.flush()
        return req, next(d for who, d in reversed(self.log) if who == "plant" and d[0] != REQUEST)


def test_a_retransmission_answered_twice_and_heard_after_the_confirm_is_no_refusal():
    """What the CI's slow guest showed: the plant retransmitted its REQUEST, heard the ECU's second
    RESPONSE after it had sent its CONFIRM, and replay's ECU counted a refusal the live ECU never
    made (EM_AuthDiag's SIM_FvSync_rejected 1, recorded 0)."""
    bus = Bus(lag=2)
    _, req = bus.plant.start()
    bus.put(req, req)
    bus.flush()
    kinds = [(who, d[0]) for who, d in bus.log]
    assert kinds.index(("ecu", RESPONSE), kinds.index(("ecu", RESPONSE)) + 1) > kinds.index(("plant", CONFIRM)), kinds
    assert state(bus.live) == (bus.plant.session, 1, 0)
    assert state(replayed(bus.log)) == state(bus.live)


@pytest.mark.parametrize("lag", [0, 1, 2, 3])
@pytest.mark.parametrize("then", ["nothing", "a copy of the REQUEST", "a forged REQUEST", "a short frame",
                                  "an earlier run's frames", "an earlier session's frames after a resync"])
def test_replay_has_the_live_ecus_sessions_and_refusals(lag, then):
    """Answers heard 0-3 frames late, the REQUEST retransmitted twice, then a third node's frames."""
    old = Bus()
    old.handshake()
    bus = Bus(lag)
    _, req = bus.plant.start()
    bus.put(req, req, req)
    bus.flush()
    if then == "a copy of the REQUEST":
        bus.put(req, req)
    elif then == "a forged REQUEST":
        bus.put(bytes([REQUEST]) + os.urandom(7))
    elif then == "a short frame":
        bus.put(bytes([REQUEST, 1, 2, 3, 4]))
    elif then == "an earlier run's frames":
        bus.put(*(d for who, d in old.log if who == "plant"))
    elif then == "an earlier session's frames after a resync":
        first_req, first_confirm = req, next(d for who, d in bus.log if who == "plant" and d[0] != REQUEST)
        bus.handshake()
        bus.put(first_req, first_confirm)   # the rig's replay:SIM_FvSync attack after a resync
        bus.flush()
    assert bus.live.sessions == (2 if "resync" in then else 1) and bus.plant.session == bus.live.session
    assert state(replayed(bus.log)) == state(bus.live), bus.log


def test_an_earlier_sessions_confirm_copied_after_a_resync_does_not_bring_it_back():
    """Live the ECU's epoch key turned with the new session, so the old CONFIRM no longer verifies;
    replay took it with the old session's recorded answer and went back to session 1, and a frame
    of session 1 then passed as genuine in the log's authenticity judge."""
    from vehicle_sim.bench.logs.authenticity import LogAuthenticity

    bus = Bus()
    _, confirm1 = bus.handshake()
    s1 = bus.live.session
    old_pedals = bus.plant.sign(PEDALS, PEDALS.encode({"accel_pedal_pct": 100.0, "brake_pedal_pct": 0.0}))
    bus.handshake()
    bus.put(confirm1)
    assert state(bus.live)[1:] == (2, 1)
    again = replayed(bus.log)
    assert state(again) == state(bus.live) and again.session != s1
    judge = LogAuthenticity(CODEC, load_keys())
    for who, data in bus.log:
        judge.on_handshake(SIM if who == "plant" else EM, data)
    assert bus.live.verify(PEDALS, old_pedals) is not None
    assert not judge.genuine(PEDALS.frame_id, old_pedals)


def test_a_storm_of_an_earlier_runs_requests_before_the_answer_is_heard_keeps_the_genuine_one():
    old = node("plant")
    _, old_request = old.start()
    bus = Bus(lag=LogSessions.KEEP - 1)
    _, req = bus.plant.start()
    bus.put(req, *[old_request] * (LogSessions.KEEP - 1))
    bus.flush()
    assert bus.live.sessions == 1
    assert state(replayed(bus.log)) == state(bus.live)


def test_distinct_valid_requests_up_to_keep_between_a_request_and_its_answer_are_ridden_out():
    earlier = [node("plant").start()[1] for _ in range(LogSessions.KEEP - 1)]
    bus = Bus(lag=LogSessions.KEEP - 1)
    _, req = bus.plant.start()
    bus.put(req, *earlier)
    bus.flush()
    assert state(replayed(bus.log)) == state(bus.live) and bus.live.sessions == 1


def test_an_older_recorders_order_with_forged_answers_around_the_genuine_one():
    """The EM's answer logged before the plant's REQUEST (an older recorder: the plant's frames
    waited for their tick), and forged RESPONSE-like frames on EM_FvSync (no key needed)."""
    plant, live = node("plant"), node("ecu")
    _, req = plant.start()
    ((_, resp),) = live.on_sync(req)
    forged = [bytes([RESPONSE]) + os.urandom(7) for _ in range(LogSessions.KEEP - 1)]
    ((_, confirm),) = plant.on_sync(resp)
    live.on_sync(confirm)
    log = [("ecu", f) for f in forged[:4]] + [("ecu", resp)] + [("ecu", f) for f in forged[4:]]
    log += [("plant", req), ("plant", confirm)]
    assert state(replayed(log)) == state(live) and live.sessions == 1


def test_random_logs_of_retransmissions_copies_and_resyncs_replay_as_they_ran():
    """Seeded random runs: 1-3 handshakes, each REQUEST sent 1-4 times, answers 0-6 frames late,
    copies of any frame of the run so far, forgeries and short frames between."""
    rng = random.Random(20261225)
    for _ in range(300):
        bus = Bus(rng.randrange(7))
        for _hs in range(rng.randint(1, 3)):
            _, req = bus.plant.start()
            bus.put(*[req] * rng.randint(1, 4))
            for _x in range(rng.randrange(4)):
                ours = [d for who, d in bus.log if who == "plant"]
                bus.put(rng.choice([rng.choice(ours), bytes([REQUEST]) + os.urandom(7), b"\x01\x02"]))
            bus.flush()
        assert state(replayed(bus.log)) == state(bus.live), bus.log


def old_run() -> tuple[bytes, bytes, bytes, bytes, int]:
    """An earlier run's handshake as its log has it (same keys), and a pedals frame of its session."""
    plant, ecu = node("plant"), node("ecu")
    _, req = plant.start()
    ((_, resp),) = ecu.on_sync(req)
    ((_, confirm),) = plant.on_sync(resp)
    ecu.on_sync(confirm)
    assert ecu.session is not None
    return req, resp, confirm, plant.sign(PEDALS, PEDALS.encode({"accel_pedal_pct": 100.0, "brake_pedal_pct": 0.0})), ecu.session


def judged(log):
    from vehicle_sim.bench.logs.authenticity import LogAuthenticity

    judge = LogAuthenticity(CODEC, load_keys())
    for who, data in log:
        judge.on_handshake(SIM if who == "plant" else EM, data)
    return judge


UNPROVEN = pytest.mark.xfail(strict=True, reason=(
    "the copied CONFIRM comes before the ECU's own answer proves it a copy: replay takes it and reports the run "
    "as different (dbc/secoc_log.py says why it is not taken back)"))


@pytest.mark.parametrize("order", ["its answer copied before the ECU's", "its answer copied before its REQUEST",
                                   pytest.param("its CONFIRM before the ECU's answer", marks=UNPROVEN),
                                   "before the plant's first handshake"])
def test_an_earlier_runs_whole_handshake_copied_in_sets_up_nothing(order):
    """A keyless third node copies an earlier run's REQUEST, RESPONSE and CONFIRM (both ids) into this
    run. The copied RESPONSE has a genuine EM MAC; the live ECU answered the copied REQUEST with a
    nonce of its own and refused the CONFIRM. Replay and the authenticity judge took the old run's
    session, believed its pedals frame and refused the plant's own."""
    old_req, old_resp, old_confirm, old_pedals, old_session = old_run()
    plant, live = node("plant"), node("ecu")
    log: list[tuple[str, bytes]] = []

    def to_ecu(data: bytes) -> list[bytes]:
        log.append(("plant", data))
        return [d for _, d in live.on_sync(data)]

    def heard(data: bytes) -> None:
        log.append(("ecu", data))
        for _, d in plant.on_sync(data):
            to_ecu(d)

    def genuine_handshake() -> None:
        _, req = plant.start()
        for d in to_ecu(req):
            heard(d)

    if order != "before the plant's first handshake":
        genuine_handshake()
    if order in ("its answer copied before the ECU's", "before the plant's first handshake"):
        (answer,) = to_ecu(old_req)
        heard(old_resp)
        heard(answer)
        to_ecu(old_confirm)
    elif order == "its answer copied before its REQUEST":
        heard(old_resp)
        (answer,) = to_ecu(old_req)
        heard(answer)
        to_ecu(old_confirm)
    else:   # the slow ECU's answer heard only after the copied CONFIRM
        (answer,) = to_ecu(old_req)
        heard(old_resp)
        to_ecu(old_confirm)
        heard(answer)
    if order == "before the plant's first handshake":
        genuine_handshake()
    assert live.sessions == 1 and live.sync_rejected == 1 and plant.session == live.session
    again = replayed(log)
    assert state(again) == state(live) and again.session != old_session, log
    judge = judged(log)
    now = plant.sign(PEDALS, PEDALS.encode({"accel_pedal_pct": 10.0, "brake_pedal_pct": 0.0}))
    assert (live.verify(PEDALS, old_pedals) is None, live.verify(PEDALS, now) is None) == (False, True)
    assert (judge.genuine(PEDALS.frame_id, old_pedals), judge.genuine(PEDALS.frame_id, now)) == (False, True)


def test_answers_to_many_copied_requests_before_the_confirm_do_not_push_the_plants_out():
    """The plant's answer is heard, then KEEP copied REQUESTs of earlier runs are answered and
    heard before the plant's CONFIRM gets onto the bus."""
    earlier = [node("plant").start()[1] for _ in range(4 * LogSessions.KEEP)]
    plant, live = node("plant"), node("ecu")
    _, req = plant.start()
    ((_, resp),) = live.on_sync(req)
    log = [("plant", req), ("ecu", resp)]
    ((_, confirm),) = plant.on_sync(resp)
    for r in earlier:
        ((_, a),) = live.on_sync(r)
        log += [("plant", r), ("ecu", a)]
    live.on_sync(confirm)
    log.append(("plant", confirm))
    assert state(replayed(log)) == state(live) and live.sessions == 1


def test_a_request_pushed_out_of_the_waiting_list_finds_its_answer_at_the_confirm():
    """More than KEEP distinct valid REQUESTs between the plant's REQUEST and its late answer, and
    the plant confirms at once: no retransmission takes the REQUEST in again."""
    earlier = [node("plant").start()[1] for _ in range(LogSessions.KEEP + 1)]
    plant, live = node("plant"), node("ecu")
    _, req = plant.start()
    log = [("plant", req)]
    outs = live.on_sync(req)
    for r in earlier:
        log.append(("plant", r))
        outs += live.on_sync(r)
    log.append(("ecu", outs[0][1]))
    ((_, confirm),) = plant.on_sync(outs[0][1])
    live.on_sync(confirm)
    log.append(("plant", confirm))
    log += [("ecu", a) for _, a in outs[1:]]
    assert state(replayed(log)) == state(live) and live.sessions == 1


def test_a_flood_of_answer_like_frames_costs_no_mac_once_every_request_is_answered():
    """The recorder follows the sessions live: a flood on EM_FvSync must not take its time (on a
    hostile log it cost 64 MACs a frame before)."""
    bus = Bus()
    bus.handshake()
    ecu = node("ecu")
    follow = LogSessions(ecu)
    for who, data in bus.log:
        follow.on_frame(SIM if who == "plant" else EM, data)
    macs = 0
    check = ecu.is_response_to

    def counted(data: bytes, request_nonce: int) -> bool:
        nonlocal macs
        macs += 1
        return check(data, request_nonce)

    ecu.is_response_to = counted  # type: ignore[method-assign]
    for _ in range(5000):
        follow.on_frame(EM, bytes([RESPONSE]) + os.urandom(7))
    assert macs == 0 and len(follow._unplaced) <= LogSessions.KEEP and ecu.session == bus.live.session
    _, req = Bus().plant.start()
    follow.on_frame(SIM, req)   # a REQUEST arriving: each kept answer tried once, and no more
    assert macs <= LogSessions.KEEP
