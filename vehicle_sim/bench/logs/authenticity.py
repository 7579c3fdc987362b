"""Which frames of a recording of a shared bus their senders can have sent.

A recorder hears the whole bus: a babbling node's frames, a forger's and a copier's on the
rig's own ids are in the log beside the genuine ones. A receiver refuses such a frame - it
fails the matrix's own check (length, E2E CRC) or, on an authenticated id, its MAC - so a
reader that infers from the frames must refuse it too: one in 256 random payloads passes a
CRC, and a ``SIM_Sync`` believed from a forger moves the reader's tick a minute off (every
genuine sync after it looks implausible), a forged counter looks like lost frames.

``LogAuthenticity`` answers "could this frame be its sender's?" in log order. The freshness
sessions come back from the log's handshakes through ``dbc.secoc_log.LogSessions``, as replay's
ECU gets them; each authenticated id then keeps its own receiver (the freshness window of
``dbc.secoc``), for the EM's frames as for the plant's. Before the first session no
authenticated frame is genuine: the live nodes took none then either. A log whose
handshakes do not verify with the keys given (recorded with other keys) has no session,
and replay says so.
"""

from __future__ import annotations

from collections import Counter

from dbc.bus.keys import load_keys
from dbc.codec import AUTHENTIC_BYTES
from dbc.secoc import SecOC, _Rx
from dbc.secoc_log import LogSessions


class LogAuthenticity:
    """Fed a log's frames in order: ``on_handshake`` for the freshness handshakes, ``genuine`` for the rest."""

    def __init__(self, codec, keys=None) -> None:
        self.codec = codec
        self.secured = {m.frame_id: m for m in codec.messages if m.secured}
        self.refused: Counter = Counter()     # message name -> frames that cannot be its sender's
        self.secoc = self.sessions = None
        if self.secured:
            self.secoc = SecOC(codec, keys or load_keys(), "ecu")
            self.sessions = LogSessions(self.secoc)
        self._rx: dict = {}
        self._session: int | None = None

    @property
    def session(self) -> int | None:
        """The freshness session the log is in at this frame (None: none yet, or no authentication)."""
        return self.secoc.session if self.secoc is not None else None

    def on_handshake(self, fid: int, data: bytes, t_s: float = 0.0) -> bool:
        """A handshake frame of the log (either side's) at ``t_s`` (the clock ``genuine`` is given);
        whether it began a new session (a forged or copied one never does)."""
        if self.sessions is None or self.secoc is None:   # (both set, or neither)
            return False
        before = self.secoc.session
        self.sessions.on_frame(fid, data, t_s)
        return self.secoc.session != before

    def intact(self, fid: int, data: bytes) -> bool:
        """The matrix's own check (length, E2E CRC): a frame failing it is refused whole by any receiver."""
        m = self.codec.by_id.get(fid)
        if m is None or m.check(data) is None:
            return True
        self.refused[m.name] += 1
        return False

    def genuine(self, fid: int, data: bytes, t_s: float = 0.0) -> bool:
        """Whether the frame can be its sender's: intact, and on an authenticated id verified in the
        log's session at a counter ahead of that id's last genuine frame (a copy is not)."""
        m = self.secured.get(fid)
        if m is None:
            return self.intact(fid, data)
        secoc = self.secoc
        assert secoc is not None  # made wherever self.secured has an id
        session = secoc.session
        if session is None or len(data) != m.length:
            self.refused[m.name] += 1
            return False
        if session != self._session:   # a new session: every counter starts anew
            self._session, self._rx = session, {}
        st = self._rx.get(fid)
        if st is None:
            st = self._rx[fid] = _Rx()
        mac = bytes(data[AUTHENTIC_BYTES + 1:])
        cand = secoc._ahead(m, st, bytes(data[:AUTHENTIC_BYTES]), data[AUTHENTIC_BYTES], mac, session)
        if cand is None:
            self.refused[m.name] += 1
            return False
        st.accept(cand, mac, t_s)
        return True
