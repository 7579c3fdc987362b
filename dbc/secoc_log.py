"""The energy manager's freshness sessions again, from a recording of the bus (``LogSessions``).

Readers of a log that feed its plant frames into an ECU (replay) or judge which of its
frames its senders can have sent (vehicle_sim.bench.logs.authenticity) need the sessions the
recorded ECU had, and the refusals it counted (replay compares EM_AuthDiag). The ECU's
nonces were random: it answers a REQUEST's N_p with N_e = CMAC(N_p) under an epoch key that
turns with every session it sets up (dbc.secoc). The log holds those answers, in the EM's
RESPONSE frames. What makes them usable:

- the plant's frames (REQUEST, CONFIRM, and whatever else was on its id) are in the log in
  the order the ECU took them. Each is handed to an ECU-side ``SecOC`` where it is, so that
  ECU refuses what the live one refused and sets a session up where it did;
- the EM's answers are where the plant heard them. That may be after the plant's next frames:
  a slow ECU answers a retransmitted REQUEST twice, and the plant hears the second answer
  after its CONFIRM. In a log of an older recorder the answer comes before its REQUEST;
- one epoch always answers an N_p with the same nonce, and two epochs with different ones,
  and the ECU's answers come out in the order it gave them. So the k-th new nonce heard for
  an N_p answers that N_p's REQUEST in the k-th epoch one reached the ECU in, and the epoch
  is read off where that REQUEST is in the log.

A CONFIRM then verifies in replay exactly when it verified live: with the answer of the epoch
the ECU is in. A copy of an earlier session's CONFIRM is refused, as it was live.

A keyless third node can also copy an earlier run's whole handshake (same keys): its REQUEST,
the EM's RESPONSE to it and the CONFIRM. The copied RESPONSE carries a genuine EM MAC, and the
live ECU answered the copied REQUEST with a nonce of its own epoch, so the log holds two
answers to one N_p in one epoch. A fresh REQUEST of the plant never has two (its N_p is new, and
no one without the EM's key can answer it). So a second answer proves the N_p a copy, and no
CONFIRM naming it is taken. Where the copied CONFIRM comes before the ECU's own answer is
heard, nothing yet tells it from the plant's: replay takes it, and its ECU is in the earlier
run's session until the plant's next handshake. Replay then reports the run as different (the
plant's frames do not verify there); it never hides the difference. Taking the set-up back
once the answer comes was tried, and is not done: the frames of the epoch in between (the
plant's REQUESTs filed in it, the authenticity judge's receivers, a second copied set-up) would
all have to be taken back with it.

Written here rather than taken from a library: AUTOSAR's SecOC leaves freshness management to
the project, and no reader of recorded SecOC handshakes exists to take.

Bounds (a log is hostile). MACs a frame: at most 2 KEEP for an answer not heard before (the
REQUESTs waiting for theirs, this epoch's answers), at most KEEP for a REQUEST or CONFIRM (the
answers heard before their REQUEST); a flood of answer-like frames costs none once every REQUEST
has its answer and a session is set up. Memory: the answers
of KEPT nonces in KEEP epochs each, KEPT REQUEST arrivals, KEPT nonces proved copies. More than
KEEP distinct valid REQUESTs (an earlier run's, copied in) between a REQUEST and its answer push
it out of the waiting list; the answer is then found at the CONFIRM, among the KEEP kept.

Not followed: a restart of the recorded ECU within a run (a new epoch, and no session). The
log does not say when one happened.
"""

from __future__ import annotations

import os
from collections import OrderedDict, deque

from dbc.secoc import CONFIRM, RESPONSE, SecOC

KEEP = 16
KEPT = 1024


def _bounded_add(d: OrderedDict, key, value=None, limit: int = KEPT) -> None:
    d[key] = value
    d.move_to_end(key)
    while len(d) > limit:
        d.popitem(last=False)


class LogSessions:
    """Fed a log's handshake frames in order (``on_frame``), brings an ECU-side ``SecOC`` to the
    recorded ECU's sessions, so that it signs and verifies as that ECU did."""

    KEEP = KEEP

    def __init__(self, ecu: SecOC) -> None:
        self.ecu = ecu
        self._waiting: OrderedDict[tuple[int, int], None] = OrderedDict()   # (N_p, epoch) with no answer heard
        self._arrived: OrderedDict[tuple[int, int], None] = OrderedDict()   # (N_p, epoch) the ECU answered
        self._unplaced: deque[bytes] = deque(maxlen=KEEP)   # answers heard before their REQUEST
        self._answers: OrderedDict[int, dict[int, int]] = OrderedDict()    # N_p -> epoch -> N_e
        self._heard: set[int] = set()   # every N_e placed (bounded with _answers): a copy is no news
        self._this_epoch: list[int] = []   # N_p answered in the epoch the ECU is in
        self._copied: OrderedDict[int, None] = OrderedDict()   # N_p proved an earlier run's
        ecu.responder_nonce = self._recorded_nonce

    def _recorded_nonce(self, request_nonce: int) -> int:
        # The recorded answer of the epoch the ECU is in; none (or a copied N_p): a nonce no CONFIRM names.
        n = None if request_nonce in self._copied else self._answers.get(request_nonce, {}).get(self.ecu.sessions)
        return n if n is not None else int.from_bytes(os.urandom(4), "little") or 1

    def on_frame(self, fid: int, data: bytes, now: float = 0.0) -> list[tuple[int, bytes]]:
        """A handshake frame of the log (either side's), at ``now`` on the reader's clock (the one
        it verifies frames with); returns what the ECU answered."""
        plant, em = self.ecu.peer_sync, self.ecu.own_sync
        if plant is None or em is None:
            return []
        data = bytes(data)
        if fid == plant.frame_id:
            nonce = int.from_bytes(data[1:5], "little")
            if self.ecu.answers(data):
                self._arrive(nonce)
            elif len(data) == plant.length and data[0] == CONFIRM:
                return self._confirm(nonce, data, now)
            return self.ecu.on_sync(data, now)   # where the live ECU took it: refused or not, as it was
        if fid == em.frame_id and len(data) == em.length and data[0] == RESPONSE:
            self._on_answer(data)
        return []

    def _arrive(self, n_p: int) -> None:
        """A REQUEST of ``n_p`` the ECU answers, in the epoch it is in now."""
        epoch = self.ecu.sessions
        if (n_p, epoch) in self._arrived:
            return   # a retransmission or a copy: the same answer
        _bounded_add(self._arrived, (n_p, epoch))
        if not self._from_unplaced(n_p, epoch):
            _bounded_add(self._waiting, (n_p, epoch), limit=KEEP)

    def _from_unplaced(self, n_p: int, epoch: int) -> bool:
        for ans in self._unplaced:
            if int.from_bytes(ans[1:5], "little") not in self._heard and self.ecu.is_response_to(ans, n_p):
                self._unplaced.remove(ans)
                self._place(n_p, epoch, int.from_bytes(ans[1:5], "little"))
                return True
        return False

    def _confirm(self, n_p: int, data: bytes, now: float) -> list[tuple[int, bytes]]:
        epoch = self.ecu.sessions
        if (n_p, epoch) in self._arrived and epoch not in self._answers.get(n_p, {}):
            self._waiting.pop((n_p, epoch), None)
            self._from_unplaced(n_p, epoch)   # its answer heard while the REQUEST was pushed out of waiting
        before = self.ecu.sessions
        out = self.ecu.on_sync(data, now)
        if self.ecu.sessions != before:   # set up: the ECU's epoch turned
            self._this_epoch = []
        return out

    def _on_answer(self, data: bytes) -> None:
        n_e = int.from_bytes(data[1:5], "little")
        if n_e in self._heard:
            return   # an answer heard again (the second answer to a retransmission, or a copy)
        for n_p in self._this_epoch:
            if self.ecu.is_response_to(data, n_p):
                _bounded_add(self._copied, n_p)   # two answers in one epoch: an earlier run's N_p
                return
        for n_p, epoch in self._waiting:   # the oldest first, as the ECU answered them
            if self.ecu.is_response_to(data, n_p):
                del self._waiting[(n_p, epoch)]
                self._place(n_p, epoch, n_e)
                return
        if data not in self._unplaced:
            self._unplaced.append(data)

    def _place(self, n_p: int, epoch: int, n_e: int) -> None:
        per_epoch = self._answers.setdefault(n_p, {})
        self._answers.move_to_end(n_p)
        per_epoch[epoch] = n_e
        self._heard.add(n_e)
        if epoch == self.ecu.sessions and n_p not in self._this_epoch:
            self._this_epoch = [*self._this_epoch[-(KEEP - 1):], n_p]
        while len(per_epoch) > KEEP:
            self._heard.discard(per_epoch.pop(min(per_epoch)))
        while len(self._answers) > KEPT:
            _, gone = self._answers.popitem(last=False)
            self._heard.difference_update(gone.values())
