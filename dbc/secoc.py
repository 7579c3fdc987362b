"""Authenticated frames: AUTOSAR SecOC profile 1 on the rig's classic CAN frames.

CRC-8 and the alive counter (dbc.e2e) detect corruption, not intent: any node
on the bus can compute them. The messages of opener.dbc that command torque,
pace the lock-step, or carry the driver's pedals are *secured* instead (the DBC
says which: ``secoc_fv`` + ``secoc_mac`` signals and a ``SecOCDataId``):

* frame = 4 authentic bytes | FV (the freshness value's low 8 bits) | MAC
  (3 bytes): SecOC profile 1, "24Bit-CMAC-8Bit-FV";
* MAC = AES-128 CMAC (``cryptography``) over SecOCDataId (2 bytes, big
  endian) | the 4 authentic bytes | the full 64-bit freshness value (8 bytes,
  big endian), truncated to its first 24 bits; the key is the sending node's;
* freshness value = session (32 bits) << 32 | counter (32 bits), one counter
  per secured message (each has one sender: one sender/receiver pair), +1 a
  frame. The receiver keeps the last value it accepted, rebuilds the full
  value from the 8 bits the frame carries, and accepts only a value ahead of it
  by at most ``ACCEPT_WINDOW`` frames whose MAC verifies - so a frame sent
  again (a replay) never verifies, whenever it was recorded;
* a frame that fails is dropped whole and counted per message and reason:
  ``bad_mac`` (no acceptable freshness value makes the MAC verify: a forgery,
  a frame of another session, or a genuine one beyond the window), ``stale``
  (the MAC verifies at a counter already used in this session: a replay), or
  ``no_session`` (it came before any freshness session).

**The freshness session.** Counters restart with a process, so a restarted
node must never reuse a (session, counter) pair, and an attacker must not be
able to make a receiver go back to an old session. Each run starts a new
session with a three-frame handshake, in which each side contributes a nonce
and proves with its MAC that it saw the other's:

    plant  SIM_FvSync REQUEST  (N_p, MAC_SIM(REQUEST, N_p, 0))
    EM     EM_FvSync  RESPONSE (N_e, MAC_EM(RESPONSE, N_e, N_p))  -> the plant switches to session N_p ^ N_e
    plant  SIM_FvSync CONFIRM  (N_p, MAC_SIM(CONFIRM, N_p, N_e))  -> the EM switches too

The plant, the lock-step master, always starts it; the EM answers. Copies of
any of these frames change nothing (docs/security.md has the state machine):
the plant re-sends the *same* REQUEST while its attempt is in flight and takes
only a RESPONSE over its own nonce; the EM's nonce is a function of the
request's and of an epoch key that turns with every session, so a copied
REQUEST gets the same answer, and a CONFIRM verifies once.

**Losing sync.** A receiver whose frames of one message keep failing over
several periods (more than ``ACCEPT_WINDOW`` frames lost) has lost freshness
sync: the EM says so in a RESYNC hint bound to the session and numbered (a
copy is refused), the plant - or a plant receiver itself - starts a new
session at once. An EM without any session sends a session-less hint, honoured
only when the plant has heard no verified EM frame for ``RESYNC_QUIET_S``.

**Keys**: one AES-128 key per sending node, handed over as a ``KeySet``, which
has no repr of them: keys are never printed, logged or attached to a log. Key
files (``--keys FILE``) and the development set are read and written by
dbc.bus.keys; this module knows no file.

Why the CMAC is not hand-written: ``cryptography``'s CMAC (OpenSSL) is the
well-kept implementation; the rig prepares one CMAC object per key and copies
it per frame (0.7 us, against 2.3 us for a new object; scripts/bench_secoc.py).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass

from dbc import DbcError
from dbc.codec import AUTHENTIC_BYTES, KIND_SIGNAL, NONCE_SIGNAL, RIG_EM_NODE, Codec, MessageCodec
from dbc.common.errors import OpenerError

MAC_BYTES = 3
KEY_BYTES = 16
ACCEPT_WINDOW = 1024     # frames a receiver may have missed: 10 s of a 10 ms message (<= 4 MAC checks a frame)
REPLAY_MEMORY = 1 << 22  # accepted frames per message and session whose MAC is kept to prove a replay stale (12 MiB, 11 h at 10 ms)
RESYNC_QUIET_S = 0.5     # the plant honours an EM's session-less resync hint only after this long without a verified EM frame
HINT_INTERVAL_S = 0.2    # an EM hints at most this often (no session, or freshness sync lost)
LOST_SYNC_FRAMES = 3     # unverifiable frames of a message with consecutive freshness bytes, over as many of its periods, that mean "sync lost"
LOST_SYNC_KEPT = 2       # failing freshness bytes a receiver remembers while looking for such a run (one forgery between two)

REQUEST, RESPONSE, CONFIRM, RESYNC = 1, 2, 3, 4
KIND_NAMES = {REQUEST: "request", RESPONSE: "response", CONFIRM: "confirm", RESYNC: "resync"}
MASTER = "plant"         # the side that starts a session (the lock-step master)
REASONS = ("bad_mac", "stale", "no_session")


class KeyFileError(OpenerError, ValueError):
    """A key file that cannot be used; one line (never with a key in it)."""


@dataclass(frozen=True, repr=False)
class KeySet:
    keys: dict
    source: str
    development: bool

    def __repr__(self) -> str:  # keys never go into a message, a log or a traceback
        return f"KeySet({self.source!r}, nodes={sorted(self.keys)}, development={self.development})"

    def describe(self) -> str:
        if self.development:
            return f"the DEVELOPMENT keys ({self.source}: published with the source, for virtual buses only)"
        return f"keys from {self.source}"


class _Cmac:
    """The truncated AES-128 CMAC of one key."""

    __slots__ = ("_base",)

    def __init__(self, key: bytes) -> None:
        from cryptography.hazmat.primitives import cmac
        from cryptography.hazmat.primitives.ciphers import algorithms

        self._base = cmac.CMAC(algorithms.AES(key))

    def tag(self, data: bytes) -> bytes:
        c = self._base.copy()
        c.update(data)
        return c.finalize()[:MAC_BYTES]


class _Rx:
    """One secured message's receiver in one freshness session."""

    __slots__ = ("fails", "first_t", "last_ok_t", "latest", "lost", "macs", "runs")

    def __init__(self) -> None:
        self.latest = 0              # the counter of the last accepted frame of this session
        # The MAC of every accepted counter, in 256 buckets by the FV byte the frame carries (counter
        # c at 3 * (c >> 8) of bucket c & 0xFF, zeros for counters never seen): a replay from any
        # time of the session is found by one bytes.find over 1/256 of them (~1 KB for 2474 s).
        self.macs = [bytearray() for _ in range(256)]
        self.fails = 0               # frames in a row that did not verify
        # The failing frames' freshness bytes, each with the length of the run of consecutive bytes it
        # ends (the last LOST_SYNC_KEPT): a sender beyond the window counts up, a babbler's bytes are
        # random (a run of 3 from them about once in 16,000 frames with 2 kept; 16 kept: once in 280).
        self.runs: dict[int, int] = {}
        self.last_ok_t: float | None = None
        # when this receiver saw its first frame of the session, on the clock verify is given (the
        # handshake's may be another: the ECU verifies inputs on its tick clock)
        self.first_t: float | None = None
        self.lost = False            # sync loss reported since the last accepted frame

    def accept(self, counter: int, mac: bytes, now: float) -> None:
        if counter <= REPLAY_MEMORY:
            bucket = self.macs[counter & 0xFF]
            gap = 3 * (counter >> 8) - len(bucket)
            if gap > 0:
                bucket += bytes(gap)
            bucket += mac
        self.latest = counter
        self.fails = 0
        self.runs.clear()
        self.last_ok_t = now
        self.lost = False

    def failed(self, t: int) -> int:
        """A frame with freshness byte ``t`` did not verify: the run of consecutive failing bytes it ends."""
        runs = self.runs
        run = runs.pop((t - 1) & 0xFF, 0) + 1
        runs[t] = run
        if len(runs) > LOST_SYNC_KEPT:
            del runs[next(iter(runs))]
        return run

    def used(self, t: int, mac: bytes) -> int | None:
        """The counter an accepted frame with FV byte ``t`` and this MAC had, if any."""
        buf = self.macs[t]
        i = buf.find(mac)
        while i >= 0 and i % 3:
            i = buf.find(mac, i + 1)
        return (i // 3) << 8 | t if i >= 0 else None


class SecOC:
    """One node's SecOC: its keys, the freshness session, its send counters, its receivers.

    ``side`` is "plant" or "ecu"; the node sends the secured messages whose sender is
    (plant) or is not (ecu) a plant node, and verifies the others. ``nonce`` is where
    fresh random numbers come from (``os.urandom``; a replay hands in the log's).

    The handshake's state (docs/security.md, "The handshake as a state machine"): the
    session in use (``session``; None before the first), the previous one's receivers
    for the frames still in flight when it changed (``_previous``), and per side the
    attempt in flight - the plant's outstanding REQUEST nonce (``_attempt``), the EM's
    answer key (``_epoch``: the EM keeps no table of answered REQUESTs, so no number of
    copied or replayed REQUESTs can push the genuine one out)."""

    def __init__(self, codec: Codec, keys: KeySet, side: str, nonce: Callable[[], int] | None = None,
                 log: Callable[[str], None] | None = None) -> None:
        self.codec = codec
        self.keys = keys
        self.side = side
        self.log = log or (lambda s: None)
        self.nonce = nonce or (lambda: int.from_bytes(os.urandom(4), "little") or 1)
        ours = (lambda m: RIG_EM_NODE in m.senders) if side == "ecu" else (lambda m: RIG_EM_NODE not in m.senders)
        self.sends = {m.frame_id: m for m in codec.messages if m.secured and ours(m)}
        self.verifies = {m.frame_id: m for m in codec.messages if m.secured and not ours(m)}
        hs = [m for m in codec.messages if m.handshake]
        self.own_sync = next((m for m in hs if ours(m)), None)
        self.peer_sync = next((m for m in hs if not ours(m)), None)
        if (self.sends or self.verifies) and (self.own_sync is None or self.peer_sync is None):
            raise DbcError(f"the DBC authenticates {', '.join(sorted(m.name for m in codec.messages if m.secured))} "
                           "but lacks a freshness handshake message of "
                           + ("each node" if self.own_sync is None and self.peer_sync is None else
                              "the energy manager" if (self.own_sync is None) == (side == "ecu") else "the plant")
                           + " (secoc_mac and fv_kind, fv_nonce: docs/security.md)")
        needed = {s for m in (*self.sends.values(), *self.verifies.values(), *hs) for s in m.senders[:1]}
        missing = sorted(needed - set(keys.keys))
        if missing:
            raise KeyFileError(f"{keys.source}: no key for {', '.join(missing)} (the DBC's authenticated messages "
                               f"are sent by {', '.join(sorted(needed))})")
        self._mac = {n: _Cmac(keys.keys[n]) for n in needed}
        self._period = {fid: (m.cycle_time_ms or 10) / 1000.0 for fid, m in self.verifies.items()}
        self.session: int | None = None
        self.session_nonce: int | None = None        # the plant's nonce of the session in use (a copy of its REQUEST)
        self.sessions = 0                           # sessions set up so far
        self.tx = dict.fromkeys(self.sends, 0)     # the counter of the last frame sent, per message
        self.rx = {fid: _Rx() for fid in self.verifies}
        self._previous: tuple[int, dict] | None = None   # plant: (session, receivers) before this one, until the EM switched
        self.rejected: dict[str, dict[str, int]] = {}   # message -> reason -> frames
        self.sync_rejected = 0
        self._attempt: int | None = None            # plant: the nonce of the REQUEST outstanding
        self._epoch = _Cmac(os.urandom(KEY_BYTES))   # EM: answers a REQUEST's nonce with a nonce of its own
        self.responder_nonce: Callable[[int], int] = self._epoch_nonce
        self._last_ok_t = 0.0
        self._last_hint_t: float | None = None
        self.handshakes_answered = 0
        self.lost_sync: str | None = None            # a message whose receiver lost freshness sync, not yet hinted
        self.lost_sync_events = 0
        self._hint_seq = 0                           # EM: lost-sync hints sent in this session
        self._hints_taken: dict[int, int] = {}       # plant: session -> the last lost-sync hint accepted in it
        self._resync_reason: str | None = None       # plant: why the attempt in flight was started, if a resync
        self.resyncs = 0                             # sessions set up because a receiver lost sync

    # -- sending -------------------------------------------------------------------
    def _mac_of(self, m: MessageCodec, authentic: bytes, fv: int) -> bytes:
        return self._mac[m.senders[0]].tag(m.sec_id_bytes + authentic + fv.to_bytes(8, "big"))

    def _fv(self, counter: int, session: int | None = None) -> int:
        return ((self.session if session is None else session) or 0) << 32 | (counter & 0xFFFFFFFF)

    def sign(self, m: MessageCodec, data: bytes, counter: int | None = None) -> bytes:
        """The frame with its freshness byte and MAC: the next counter, or ``counter`` (a fault
        injector re-signing a frame it altered keeps the counter, a 'stale' one reuses the last)."""
        if counter is None:
            counter = self.tx[m.frame_id] + 1
            self.tx[m.frame_id] = counter
        auth = bytes(data[:AUTHENTIC_BYTES])
        return auth + bytes((counter & 0xFF,)) + self._mac_of(m, auth, self._fv(counter))

    # -- receiving -----------------------------------------------------------------
    def _ahead(self, m: MessageCodec, st: _Rx, auth: bytes, t: int, mac: bytes, session: int) -> int | None:
        """The counter ahead of ``st`` within the window with which the frame verifies, if any."""
        latest = st.latest
        cand = (latest & ~0xFF) | t
        if cand <= latest:
            cand += 0x100
        while cand - latest <= ACCEPT_WINDOW:
            if self._mac_of(m, auth, self._fv(cand, session)) == mac:
                return cand
            cand += 0x100
        return None

    def verify(self, m: MessageCodec, data: bytes, now: float = 0.0) -> str | None:
        """None for a frame to use, else why it is dropped (bad_mac, stale, no_session)."""
        fid = m.frame_id
        st = self.rx[fid]
        if st.first_t is None:
            st.first_t = now
        if self.session is None:
            why = "no_session"
        else:
            auth, t, mac = bytes(data[:AUTHENTIC_BYTES]), data[AUTHENTIC_BYTES], bytes(data[AUTHENTIC_BYTES + 1:])
            # The window of _ahead, inlined: this is every genuine frame's path.
            latest = st.latest
            cand = (latest & ~0xFF) | t
            if cand <= latest:
                cand += 0x100
            tag, head, session = self._mac[m.senders[0]].tag, m.sec_id_bytes + auth, self.session << 32
            while cand - latest <= ACCEPT_WINDOW:
                if tag(head + (session | cand).to_bytes(8, "big")) == mac:
                    st.accept(cand, mac, now)
                    self._last_ok_t = now
                    self._previous = None  # the peer is in this session: nothing of the old one is due any more
                    return None
                cand += 0x100
            # Make before break, the plant only: it switches at the RESPONSE, the EM at the CONFIRM,
            # so the EM's frames signed in between are genuine frames of the old session. The EM
            # needs none: the CONFIRM comes after every frame the plant signed in the old session.
            prev = self._previous
            if prev is not None and fid in prev[1]:
                pst = prev[1][fid]
                old = self._ahead(m, pst, auth, t, mac, prev[0])
                if old is not None:
                    pst.accept(old, mac, now)
                    self._last_ok_t = now
                    return None
            why = "bad_mac"
            # Stale, not forged, when the sender's counter proves it old: the last counter with this
            # low byte (a frame sent again, a stuck counter), or any accepted frame of the session
            # with these FV and MAC bytes (a replay from further back) - the MAC verifies at it.
            latest = st.latest
            back = latest - ((latest - t) & 0xFF)
            if back > 0 and self._mac_of(m, auth, self._fv(back)) == mac:
                why = "stale"
            else:
                old = st.used(t, mac)
                if old is not None and self._mac_of(m, auth, self._fv(old)) == mac:
                    why = "stale"
            if why == "bad_mac":
                st.fails += 1
                run = st.failed(t)
                # (since the last verified frame, or, before any, one period before this receiver's first
                # frame of the session: a forger's counting-up frames right after a new session, faster
                # than the sender's period, do not ask for the next one)
                since = st.last_ok_t if st.last_ok_t is not None else st.first_t - self._period[fid]
                # (1 ns of slack: tick times are sums of 10 ms steps in floating point)
                if run >= LOST_SYNC_FRAMES and now - since >= LOST_SYNC_FRAMES * self._period[fid] - 1e-9:
                    # Frames keep coming, none verifies, over several periods, and their freshness bytes
                    # count up: a sender beyond the window (a gap, a restarted or sleeping sender), not a
                    # forger beside a working sender - its genuine frames would verify and reset the runs -
                    # nor, but rarely, a babbler, however fast, whose bytes are random (_Rx.runs). Raised
                    # again with every such frame (a hint may be lost; hint() paces them), said once.
                    self.lost_sync = m.name
                    if st.lost:
                        return self._count(m, why)
                    st.lost = True
                    self.lost_sync_events += 1
                    self.log(f"secoc: {m.name}: freshness sync lost ({st.fails} frames in a row do not verify, "
                             "the last accepted one further back than the window); asking for a new session")
        return self._count(m, why)

    def _count(self, m: MessageCodec, why: str) -> str:
        r = self.rejected.setdefault(m.name, {})
        r[why] = r.get(why, 0) + 1
        return why

    # -- the session handshake -----------------------------------------------------
    @property
    def _own(self) -> MessageCodec:
        """This side's handshake message (the constructor refused a matrix without one)."""
        assert self.own_sync is not None
        return self.own_sync

    @property
    def _peer(self) -> MessageCodec:
        assert self.peer_sync is not None
        return self.peer_sync

    def _sync_frame(self, kind: int, nonce: int, peer_nonce: int) -> bytes:
        m = self._own
        body = m.encode({KIND_SIGNAL: kind, NONCE_SIGNAL: nonce})[:AUTHENTIC_BYTES + 1]
        return body + self._sync_mac(m, kind, nonce, peer_nonce)

    def _sync_mac(self, m: MessageCodec, kind: int, nonce: int, peer_nonce: int) -> bytes:
        return self._mac[m.senders[0]].tag(m.sec_id_bytes + bytes((kind,)) + nonce.to_bytes(4, "big")
                                           + peer_nonce.to_bytes(4, "big"))

    def _epoch_nonce(self, request_nonce: int) -> int:
        c = self._epoch._base.copy()
        c.update(request_nonce.to_bytes(4, "big"))
        return int.from_bytes(c.finalize()[:4], "little") or 1

    def _new_session(self, a: int, b: int) -> None:
        if self.session is not None and self.side == MASTER:
            self._previous = (self.session, self.rx)
            self._hints_taken = {self.session: self._hints_taken.get(self.session, 0)}
        self.session = (a ^ b) or 1
        self.session_nonce = a
        self.sessions += 1
        for fid in self.tx:
            self.tx[fid] = 0
        self.rx = {fid: _Rx() for fid in self.verifies}
        self.lost_sync = None
        self._hint_seq = 0
        # A CONFIRM answers a RESPONSE of this epoch only: none from before this session verifies again.
        self._epoch = _Cmac(os.urandom(KEY_BYTES))

    def start(self) -> tuple[int, bytes]:
        """Plant: (id, data) of a REQUEST that starts a new session (the current one stays until answered);
        while one is outstanding, the same REQUEST again (a retransmission: its answer stays valid)."""
        if self._attempt is None:
            self._attempt = self.nonce()
        return self._own.frame_id, self._sync_frame(REQUEST, self._attempt, 0)

    @property
    def starting(self) -> bool:
        return self._attempt is not None

    def answers(self, data: bytes) -> bool:
        """EM: whether ``data`` is a REQUEST it answers (verifies, and not of the session in use)."""
        m = self._peer
        if self.side == MASTER or len(data) != m.length or data[0] != REQUEST:
            return False
        nonce = int.from_bytes(data[1:5], "little")
        return nonce != self.session_nonce and bytes(data[AUTHENTIC_BYTES + 1:]) == self._sync_mac(m, REQUEST, nonce, 0)

    def is_response_to(self, data: bytes, request_nonce: int) -> bool:
        """EM: whether ``data`` is its own RESPONSE to a REQUEST of ``request_nonce`` (the MAC
        names it; a reader of a log learns so which REQUEST a recorded answer answers)."""
        m = self._own
        return (self.side != MASTER and len(data) == m.length and data[0] == RESPONSE
                and bytes(data[AUTHENTIC_BYTES + 1:]) == self._sync_mac(
                    m, RESPONSE, int.from_bytes(data[1:5], "little"), request_nonce))

    def on_sync(self, data: bytes, now: float = 0.0) -> list[tuple[int, bytes]]:
        """Take in the peer's handshake frame; returns the frames to send in answer."""
        m = self._peer
        if len(data) != m.length:
            self.sync_rejected += 1
            return []
        kind, nonce = data[0], int.from_bytes(data[1:5], "little")
        mac = bytes(data[AUTHENTIC_BYTES + 1:])
        if self.side == MASTER:
            if kind == RESPONSE and self._attempt is not None and mac == self._sync_mac(m, kind, nonce, self._attempt):
                mine = self._attempt
                self._attempt = None
                why, self._resync_reason = self._resync_reason, None
                self._new_session(mine, nonce)
                self.resyncs += why is not None
                self.log(f"secoc: freshness session {self.sessions} set up" + (f" (resync: {why})" if why else ""))
                self._last_ok_t = now
                return [(self._own.frame_id, self._sync_frame(CONFIRM, mine, nonce))]
            if kind == RESYNC:
                return self._on_hint(m, nonce, mac, now)
        else:
            if kind == REQUEST and mac == self._sync_mac(m, kind, nonce, 0):
                if nonce == self.session_nonce:
                    # A copy of the REQUEST of the session in use: the plant has its answer already.
                    self.sync_rejected += 1
                    return []
                self.handshakes_answered += 1
                # Stateless: the same REQUEST always gets the same RESPONSE, a copy changes nothing.
                return [(self._own.frame_id, self._sync_frame(RESPONSE, self.responder_nonce(nonce), nonce))]
            if kind == CONFIRM and nonce != self.session_nonce:
                mine = self.responder_nonce(nonce)
                if mac == self._sync_mac(m, kind, nonce, mine):
                    self._new_session(nonce, mine)
                    self.log(f"secoc: freshness session {self.sessions} set up")
                    return []
        self.sync_rejected += 1
        return []

    def _on_hint(self, m: MessageCodec, nonce: int, mac: bytes, now: float) -> list[tuple[int, bytes]]:
        """Plant: an EM's RESYNC hint. Bound to the session in use (or the one before) with a
        sequence number above the last: the EM lost freshness sync, a new session at once; not
        bound (the EM has no session): honoured only after RESYNC_QUIET_S without a verified EM
        frame, since a copy of it verifies for ever. One attempt at a time either way."""
        seq, lost = nonce & 0xFFFF, nonce >> 16
        for session in (self.session, self._previous[0] if self._previous else None):
            if session is not None and mac == self._sync_mac(m, RESYNC, nonce, session):
                if seq <= self._hints_taken.get(session, 0):
                    break  # a copy of a hint already taken
                self._hints_taken[session] = seq
                if self._attempt is not None:
                    return []
                name = next((x.name for x in self.codec.messages if x.secured and x.sec_data_id == lost), f"id {lost}")
                self._resync_reason = f"the energy manager lost freshness sync on {name}"
                self.log(f"secoc: {self._resync_reason}; starting a new freshness session")
                return [self.start()]
        else:
            if (mac == self._sync_mac(m, RESYNC, nonce, 0) and self._attempt is None
                    and (self.session is None or now - self._last_ok_t >= RESYNC_QUIET_S)):
                self.log("secoc: the energy manager asks for a new freshness session")
                return [self.start()]
        self.sync_rejected += 1
        return []

    def resync_due(self) -> bool:
        """Plant: one of its receivers lost sync and no attempt is in flight: start one (the master
        needs no hint). Clears the flag."""
        if self.lost_sync is None:
            return False
        lost, self.lost_sync = self.lost_sync, None
        if self._attempt is not None:
            return False
        self._resync_reason = f"this plant lost freshness sync on {lost}"
        return True

    def hint(self, now: float) -> tuple[int, bytes] | None:
        """EM: a RESYNC hint (at most every HINT_INTERVAL_S) when it has no session, or when one of
        its receivers lost freshness sync (then bound to the session, numbered), else None."""
        if self.side == MASTER or (self.session is not None and self.lost_sync is None):
            return None
        if self._last_hint_t is not None and now - self._last_hint_t < HINT_INTERVAL_S:
            return None
        self._last_hint_t = now
        if self.session is None:
            return self._own.frame_id, self._sync_frame(RESYNC, self.nonce(), 0)
        lost = next((x.sec_data_id or 0 for x in self.verifies.values() if x.name == self.lost_sync), 0)
        self.lost_sync = None
        self._hint_seq = min(0xFFFF, self._hint_seq + 1)
        return self._own.frame_id, self._sync_frame(RESYNC, lost << 16 | self._hint_seq, self.session)

    # -- reporting -----------------------------------------------------------------
    def totals(self) -> dict[str, int]:
        t = dict.fromkeys(REASONS, 0)
        for c in self.rejected.values():
            for k, v in c.items():
                t[k] += v
        return t

    def diag_signals(self) -> dict[str, int]:
        """EM_AuthDiag's values: per message and reason, saturating at 255 (the DBC names them)."""
        out = {}
        for m in self.verifies.values():
            c = self.rejected.get(m.name, {})
            out[f"{m.name}_bad_mac"] = min(255, c.get("bad_mac", 0))
            out[f"{m.name}_stale"] = min(255, c.get("stale", 0))
        if self.peer_sync is not None:
            out[f"{self.peer_sync.name}_rejected"] = min(255, self.sync_rejected)
        out["no_session"] = min(255, sum(c.get("no_session", 0) for c in self.rejected.values()))
        return out

    def report(self) -> dict:
        return {"sessions": self.sessions, "rejected": {k: dict(v) for k, v in self.rejected.items()},
                "handshake_rejected": self.sync_rejected, "lost_sync": self.lost_sync_events,
                "keys": self.keys.describe()}
