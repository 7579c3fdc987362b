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

Written here rather than taken from a library: AUTOSAR's SecOC leaves freshness management to
the project, and no reader of recorded SecOC handshakes exists to take.

Bounds (a log is hostile): KEEP REQUESTs waiting for their answer, KEEP answers waiting for
their REQUEST, the answers of KEEP nonces in KEEP epochs each. A frame costs at most KEEP MACs;
once every REQUEST has its answer, a flood of RESPONSE-like frames costs none. More than KEEP
distinct valid REQUESTs (an earlier run's, copied in) between a REQUEST and its answer push it
out, and so do more than KEEP forged answers in an older recorder's order. The plant's next
retransmission takes the REQUEST in again.

Not followed: a restart of the recorded ECU within a run (a new epoch, and no session). The
log does not say when one happened.
"""

from __future__ import annotations

import os
from collections import OrderedDict, deque

from dbc.secoc import RESPONSE, SecOC


class LogSessions:
    """Fed a log's handshake frames in order (``on_frame``), brings an ECU-side ``SecOC`` to the
    recorded ECU's sessions, so that it signs and verifies as that ECU did."""

    KEEP = 16

    def __init__(self, ecu: SecOC) -> None:
        self.ecu = ecu
        self._waiting: OrderedDict[tuple[int, int], None] = OrderedDict()   # (N_p, epoch): no answer heard yet
        self._unplaced: deque[bytes] = deque(maxlen=self.KEEP)   # answers heard before their REQUEST
        self._answers: OrderedDict[int, dict[int, int]] = OrderedDict()    # N_p -> epoch -> N_e
        self._heard: set[int] = set()   # every N_e placed (bounded with _answers): a copy is no news
        ecu.responder_nonce = self._recorded_nonce

    def _recorded_nonce(self, request_nonce: int) -> int:
        # The recorded answer of the epoch the ECU is in; none: a nonce no CONFIRM can name.
        n = self._answers.get(request_nonce, {}).get(self.ecu.sessions)
        return n if n is not None else int.from_bytes(os.urandom(4), "little") or 1

    def on_frame(self, fid: int, data: bytes, now: float = 0.0) -> list[tuple[int, bytes]]:
        """A handshake frame of the log (either side's), at ``now`` on the reader's clock (the one
        it verifies frames with); returns what the ECU answered."""
        plant, em = self.ecu.peer_sync, self.ecu.own_sync
        if plant is None or em is None:
            return []
        data = bytes(data)
        if fid == plant.frame_id:
            if self.ecu.answers(data):
                self._arrived(int.from_bytes(data[1:5], "little"))
            return self.ecu.on_sync(data, now)   # where the live ECU took it: refused or not, as it was
        if fid == em.frame_id and len(data) == em.length and data[0] == RESPONSE:
            self._on_answer(data)
        return []

    def _arrived(self, n_p: int) -> None:
        """A REQUEST of ``n_p`` the ECU answers, in the epoch it is in now."""
        epoch = self.ecu.sessions
        if epoch in self._answers.get(n_p, {}) or (n_p, epoch) in self._waiting:
            return   # a retransmission or a copy: the same answer
        for ans in self._unplaced:
            if int.from_bytes(ans[1:5], "little") not in self._heard and self.ecu.is_response_to(ans, n_p):
                self._unplaced.remove(ans)
                self._place(n_p, epoch, int.from_bytes(ans[1:5], "little"))
                return
        self._waiting[(n_p, epoch)] = None
        if len(self._waiting) > self.KEEP:
            self._waiting.popitem(last=False)

    def _on_answer(self, data: bytes) -> None:
        n_e = int.from_bytes(data[1:5], "little")
        if n_e in self._heard:
            return   # an answer heard again (the second answer to a retransmission, or a copy)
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
        while len(per_epoch) > self.KEEP:
            self._heard.discard(per_epoch.pop(min(per_epoch)))
        while len(self._answers) > self.KEEP:
            _, gone = self._answers.popitem(last=False)
            self._heard.difference_update(gone.values())
