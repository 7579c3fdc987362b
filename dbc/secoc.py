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
  or a frame of another session), ``stale`` (these exact bytes were accepted
  before: a replay), ``no_session`` (it came before any freshness session).

**The freshness session.** Counters restart with a process, so a restarted
node must never reuse a (session, counter) pair, and an attacker must not be
able to make a receiver go back to an old session. Each run starts a new
session with a three-frame handshake, in which each side contributes a fresh
random nonce and proves with its MAC that it saw the other's:

    plant  SIM_FvSync REQUEST  (N_p, MAC_SIM(REQUEST, N_p, 0))
    EM     EM_FvSync  RESPONSE (N_e, MAC_EM(RESPONSE, N_e, N_p))  -> the plant switches to session N_p ^ N_e
    plant  SIM_FvSync CONFIRM  (N_p, MAC_SIM(CONFIRM, N_p, N_e))  -> the EM switches too

The plant, the lock-step master, always starts it (before its HELLO; in real
time before its first tick); the EM answers. A replayed REQUEST only gets an
answer that nobody confirms: the current session stays. A replayed RESPONSE
or CONFIRM is bound to a nonce that is no longer outstanding and is refused.
An EM that has no session (it restarted) sends a RESYNC hint; the plant honours
one only while it has not verified an EM frame for ``RESYNC_QUIET_S``, so a
replayed hint cannot disturb a working session.

**Keys** come from a TOML key file (``--keys FILE``, ``load_keys``): one
AES-128 key per sending node. ``dev_keys.toml`` is the development set,
published with the source: used by default only on virtual buses (virtual,
udp_multicast, vcan*), and named in the run's first line. Keys are never
printed, logged or attached to a log (``KeySet`` has no repr of them).

Why the CMAC is not hand-written: ``cryptography``'s CMAC (OpenSSL) is the
well-kept implementation; the rig prepares one CMAC object per key and copies
it per frame (0.7 us, against 2.3 us for a new object; scripts/bench_secoc.py).
"""

from __future__ import annotations

import os
import stat
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from dbc.codec import AUTHENTIC_BYTES, KIND_SIGNAL, NONCE_SIGNAL, Codec, MessageCodec
from dbc.errors import OpenerError
from dbc.tomlfile import check_keys, load_toml

DEV_KEYS_PATH = Path(__file__).with_name("dev_keys.toml")
MAC_BYTES = 3
KEY_BYTES = 16
MAX_KEY_FILE_BYTES = 64 << 10
MAX_KEYS = 64

ACCEPT_WINDOW = 1024     # frames a receiver may have missed: 10 s of a 10 ms message (<= 4 MAC checks a frame)
REPLAY_MEMORY = 4096     # accepted frames per message remembered to tell a replay (stale) from a forgery
RESYNC_QUIET_S = 0.5     # the plant honours an EM's resync hint only after this long without a verified EM frame
HINT_INTERVAL_S = 0.2    # an EM without a session hints at most this often

REQUEST, RESPONSE, CONFIRM, RESYNC = 1, 2, 3, 4
KIND_NAMES = {REQUEST: "request", RESPONSE: "response", CONFIRM: "confirm", RESYNC: "resync"}
MASTER = "plant"         # the side that starts a session (the lock-step master)
REASONS = ("bad_mac", "stale", "no_session")

VIRTUAL_INTERFACES = ("virtual", "udp_multicast")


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


def load_keys(path: str | Path | None = None) -> KeySet:
    """The key set of a key file (None: the development set); KeyFileError in one line."""
    p = Path(path) if path is not None else DEV_KEYS_PATH
    try:
        st = p.stat()
    except OSError as exc:
        raise KeyFileError(f"{p}: cannot read key file ({exc.strerror or exc})") from None
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"{p}: not a regular file (a key file is read whole)")
    data = load_toml(p, "key file", KeyFileError, max_bytes=MAX_KEY_FILE_BYTES)
    check_keys(data, ("development", "keys"), "", KeyFileError, str(p))
    dev = data.get("development", False)
    if not isinstance(dev, bool):
        raise KeyFileError(f"{p}: development must be true or false")
    table = data.get("keys")
    if not isinstance(table, dict) or not table:
        raise KeyFileError(f"{p}: expected a [keys] table of NODE = \"32 hex digits\"")
    if len(table) > MAX_KEYS:
        raise KeyFileError(f"{p}: {len(table)} keys, more than {MAX_KEYS}")
    keys = {}
    for node, text in table.items():
        name = node if node.isidentifier() and len(node) <= 32 else repr(node)[:34]
        if not isinstance(text, str) or len(text) != 2 * KEY_BYTES:
            raise KeyFileError(f"{p}: key {name}: must be {2 * KEY_BYTES} hex digits (an AES-128 key)")
        try:
            keys[node] = bytes.fromhex(text)
        except ValueError:
            raise KeyFileError(f"{p}: key {name}: must be {2 * KEY_BYTES} hex digits (an AES-128 key)") from None
    return KeySet(keys, str(path) if path is not None else "dbc/dev_keys.toml", dev)


def new_key_file(path: str | Path, nodes) -> None:
    """Write a key file of fresh random keys for ``nodes`` (mode 0600; never over an existing file)."""
    text = "# SecOC keys (AES-128), one per sending node: keep this file secret\ndevelopment = false\n\n[keys]\n"
    text += "".join(f'{n} = "{os.urandom(KEY_BYTES).hex()}"\n' for n in nodes)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


def is_virtual_bus(cfg: dict) -> bool:
    """A bus no vehicle is on: python-can's virtual bus, udp_multicast, or a SocketCAN vcan."""
    iface = str(cfg.get("interface", ""))
    return iface in VIRTUAL_INTERFACES or (iface == "socketcan" and str(cfg.get("channel", "")).startswith("vcan"))


def keys_for_bus(path: str | Path | None, cfg: dict | None) -> KeySet:
    """The keys a node runs with: ``--keys FILE``, else the development set where the bus is
    virtual (or there is no bus: the embedded rig); on a real bus without --keys, KeyFileError."""
    if path is None and cfg is not None and not is_virtual_bus(cfg):
        raise KeyFileError(f"{cfg.get('interface')}:{cfg.get('channel')} is not a virtual bus: give the SecOC keys "
                           "with --keys FILE (the development keys are public; make a key file with: "
                           "python -m dbc.secoc new-keys FILE)")
    return load_keys(path)


def add_keys_arg(p) -> None:
    p.add_argument("--keys", type=Path, metavar="FILE",
                   help="SecOC key file (default: the development keys, on virtual buses only; docs/security.md)")


def node_secoc(codec: Codec, keys_path, bus_cfg: dict | None, side: str, log) -> tuple[SecOC | None, list[str]]:
    """A node's SecOC for a DBC with authenticated messages (None for one without): the keys of
    ``--keys``, or the development set on a virtual bus; KeyFileError in one line. Also the
    lines that say which keys (or that there are none), for the node to print once its bus is
    open (a node that cannot start says one line only)."""
    if not codec.secured:
        return None, []  # dbc.codec.check_rig's warning says so
    keys = keys_for_bus(keys_path, bus_cfg)
    lines = [f"{side}: SecOC with {keys.describe()}"]
    if keys.development and bus_cfg is not None and not is_virtual_bus(bus_cfg):
        lines.append(f"{side}: warning: running the DEVELOPMENT SecOC keys on {bus_cfg.get('interface')}:"
                     f"{bus_cfg.get('channel')}: they are public")
    return SecOC(codec, keys, "ecu" if side == "ecu" else "plant", log=lambda s: log(f"{side}: {s}")), lines


def secured_senders(codec: Codec) -> tuple[str, ...]:
    """The nodes that send authenticated frames: the keys a key file must hold."""
    out: list[str] = []
    for m in codec.messages:
        if m.secured or m.handshake:
            for s in m.senders:
                if s not in out:
                    out.append(s)
    return tuple(out)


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


@dataclass
class _Rx:
    latest: int = 0                  # the counter of the last accepted frame of this session
    seen: set | None = None
    order: deque | None = None

    def __post_init__(self) -> None:
        self.seen, self.order = set(), deque()

    def remember(self, data: bytes) -> None:
        if len(self.order) >= REPLAY_MEMORY:
            self.seen.discard(self.order.popleft())
        self.seen.add(data)
        self.order.append(data)


class SecOC:
    """One node's SecOC: its keys, the freshness session, its send counters, its receivers.

    ``side`` is "plant" or "ecu"; the node sends the secured messages whose sender is
    (plant) or is not (ecu) a plant node, and verifies the others. ``nonce`` is where
    fresh random numbers come from (``os.urandom``; a replay hands in the log's)."""

    def __init__(self, codec: Codec, keys: KeySet, side: str, nonce: Callable[[], int] | None = None,
                 log: Callable[[str], None] | None = None) -> None:
        from dbc.codec import RIG_EM_NODE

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
        needed = {s for m in (*self.sends.values(), *self.verifies.values(), *hs) for s in m.senders[:1]}
        missing = sorted(needed - set(keys.keys))
        if missing:
            raise KeyFileError(f"{keys.source}: no key for {', '.join(missing)} (the DBC's authenticated messages "
                               f"are sent by {', '.join(sorted(needed))})")
        self._mac = {n: _Cmac(keys.keys[n]) for n in needed}
        self.session: int | None = None
        self.sessions = 0                           # sessions set up so far
        self.tx = {fid: 0 for fid in self.sends}     # the counter of the last frame sent, per message
        self.rx = {fid: _Rx() for fid in self.verifies}
        self.rejected: dict[str, dict[str, int]] = {}   # message -> reason -> frames
        self.sync_rejected = 0
        self._init_nonce: int | None = None          # plant: the REQUEST outstanding
        self._pending: tuple[int, int] | None = None  # ecu: (plant's nonce, our nonce) answered, unconfirmed
        self._last_ok_t = 0.0
        self._last_hint_t: float | None = None
        self.handshakes_answered = 0

    # -- sending -------------------------------------------------------------------
    def _mac_of(self, m: MessageCodec, authentic: bytes, fv: int) -> bytes:
        return self._mac[m.senders[0]].tag(m.sec_data_id.to_bytes(2, "big") + authentic + fv.to_bytes(8, "big"))

    def _fv(self, counter: int) -> int:
        return ((self.session or 0) << 32) | (counter & 0xFFFFFFFF)

    def sign(self, m: MessageCodec, data: bytes, counter: int | None = None) -> bytes:
        """The frame with its freshness byte and MAC: the next counter, or ``counter`` (a fault
        injector re-signing a frame it altered keeps the counter, a 'stale' one reuses the last)."""
        if counter is None:
            counter = self.tx[m.frame_id] + 1
            self.tx[m.frame_id] = counter
        auth = bytes(data[:AUTHENTIC_BYTES])
        return auth + bytes((counter & 0xFF,)) + self._mac_of(m, auth, self._fv(counter))

    # -- receiving -----------------------------------------------------------------
    def verify(self, m: MessageCodec, data: bytes, now: float = 0.0) -> str | None:
        """None for a frame to use, else why it is dropped (bad_mac, stale, no_session)."""
        st = self.rx[m.frame_id]
        if self.session is None:
            why = "no_session"
        else:
            auth, t, mac = bytes(data[:AUTHENTIC_BYTES]), data[AUTHENTIC_BYTES], bytes(data[AUTHENTIC_BYTES + 1:])
            latest = st.latest
            cand = (latest & ~0xFF) | t
            if cand <= latest:
                cand += 0x100
            while cand - latest <= ACCEPT_WINDOW:
                if self._mac_of(m, auth, self._fv(cand)) == mac:
                    st.latest = cand
                    st.remember(bytes(data))
                    self._last_ok_t = now
                    return None
                cand += 0x100
            # Why not: the last counter with this low byte that was already used (a frame sent again,
            # or a sender whose counter is stuck), or bytes accepted before (a replay from further
            # back) make it stale; anything else is a forgery or a frame of another session.
            back = latest - ((latest - t) & 0xFF)
            stale = back > 0 and self._mac_of(m, auth, self._fv(back)) == mac
            why = "stale" if stale or bytes(data) in st.seen else "bad_mac"
        r = self.rejected.setdefault(m.name, {})
        r[why] = r.get(why, 0) + 1
        return why

    # -- the session handshake -----------------------------------------------------
    def _sync_frame(self, kind: int, nonce: int, peer_nonce: int) -> bytes:
        m = self.own_sync
        body = m.encode({KIND_SIGNAL: kind, NONCE_SIGNAL: nonce})[:AUTHENTIC_BYTES + 1]
        return body + self._sync_mac(m, kind, nonce, peer_nonce)

    def _sync_mac(self, m: MessageCodec, kind: int, nonce: int, peer_nonce: int) -> bytes:
        return self._mac[m.senders[0]].tag(m.sec_data_id.to_bytes(2, "big") + bytes((kind,)) + nonce.to_bytes(4, "big")
                                           + peer_nonce.to_bytes(4, "big"))

    def _new_session(self, a: int, b: int) -> None:
        self.session = (a ^ b) or 1
        self.sessions += 1
        for fid in self.tx:
            self.tx[fid] = 0
        for fid in self.rx:
            self.rx[fid] = _Rx()

    def start(self) -> tuple[int, bytes]:
        """Plant: (id, data) of a REQUEST that starts a new session (the current one stays until answered)."""
        self._init_nonce = self.nonce()
        return self.own_sync.frame_id, self._sync_frame(REQUEST, self._init_nonce, 0)

    @property
    def starting(self) -> bool:
        return self._init_nonce is not None

    def on_sync(self, data: bytes, now: float = 0.0) -> list[tuple[int, bytes]]:
        """Take in the peer's handshake frame; returns the frames to send in answer."""
        m = self.peer_sync
        if len(data) != m.length:
            self.sync_rejected += 1
            return []
        kind, nonce = data[0], int.from_bytes(data[1:5], "little")
        mac = bytes(data[AUTHENTIC_BYTES + 1:])
        out: list[tuple[int, bytes]] = []
        if self.side == MASTER:
            if kind == RESPONSE and self._init_nonce is not None and mac == self._sync_mac(m, kind, nonce, self._init_nonce):
                mine = self._init_nonce
                self._init_nonce = None
                self._new_session(mine, nonce)
                self.log(f"secoc: freshness session {self.sessions} set up")
                self._last_ok_t = now
                return [(self.own_sync.frame_id, self._sync_frame(CONFIRM, mine, nonce))]
            if (kind == RESYNC and mac == self._sync_mac(m, kind, nonce, 0) and self._init_nonce is None
                    and (self.session is None or now - self._last_ok_t >= RESYNC_QUIET_S)):
                self.log("secoc: the energy manager asks for a new freshness session")
                return [self.start()]
        else:
            if kind == REQUEST and mac == self._sync_mac(m, kind, nonce, 0):
                mine = self.nonce()
                self._pending = (nonce, mine)
                self.handshakes_answered += 1
                return [(self.own_sync.frame_id, self._sync_frame(RESPONSE, mine, nonce))]
            p = self._pending
            if kind == CONFIRM and p is not None and nonce == p[0] and mac == self._sync_mac(m, kind, nonce, p[1]):
                self._pending = None
                self._new_session(p[0], p[1])
                self.log(f"secoc: freshness session {self.sessions} set up")
                return out
        self.sync_rejected += 1
        return out

    def hint(self, now: float) -> tuple[int, bytes] | None:
        """EM: a RESYNC hint when it has no session (at most every HINT_INTERVAL_S), else None."""
        if self.side == MASTER or self.session is not None:
            return None
        if self._last_hint_t is not None and now - self._last_hint_t < HINT_INTERVAL_S:
            return None
        self._last_hint_t = now
        return self.own_sync.frame_id, self._sync_frame(RESYNC, self.nonce(), 0)

    # -- reporting -----------------------------------------------------------------
    def totals(self) -> dict[str, int]:
        t = {r: 0 for r in REASONS}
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
                "handshake_rejected": self.sync_rejected, "keys": self.keys.describe()}


class LogSessions:
    """The ECU's freshness sessions again, from a recording of the bus: for readers of a log
    that feed its plant frames into an ECU (replay). The ECU's nonces were random; the log
    holds them, in the EM's RESPONSE frames, so an ECU-side ``SecOC`` fed the log's handshake
    frames through ``on_frame`` comes to the recorded sessions, and signs and verifies as the
    recorded ECU did. A REQUEST is taken in once the RESPONSE that answers it is there (its
    MAC names the request's nonce): a lock-step log writes the EM's answer first, as the
    plant's frames wait for their tick."""

    KEEP = 8  # unmatched handshake frames kept (a plant repeats an unanswered request)

    def __init__(self, ecu: SecOC) -> None:
        self.ecu = ecu
        self._requests: deque = deque(maxlen=self.KEEP)
        self._responses: deque = deque(maxlen=self.KEEP)
        self._nonce: int | None = None
        ecu.nonce = self._recorded_nonce

    def _recorded_nonce(self) -> int:
        n, self._nonce = self._nonce, None
        return n if n is not None else int.from_bytes(os.urandom(4), "little") or 1

    def on_frame(self, fid: int, data: bytes) -> list[tuple[int, bytes]]:
        """A handshake frame of the log (either side's); returns what the ECU answered."""
        plant, em = self.ecu.peer_sync, self.ecu.own_sync
        data = bytes(data)
        if plant is None or em is None or len(data) != em.length:
            return []
        if fid == plant.frame_id and data[0] != REQUEST:
            return self.ecu.on_sync(data)
        if fid == plant.frame_id:
            self._requests.append(data)
        elif fid == em.frame_id and data[0] == RESPONSE:
            self._responses.append(data)
        else:
            return []
        for resp in list(self._responses):
            for req in list(self._requests):
                resp_nonce, req_nonce = int.from_bytes(resp[1:5], "little"), int.from_bytes(req[1:5], "little")
                if self.ecu._sync_mac(em, RESPONSE, resp_nonce, req_nonce) == resp[AUTHENTIC_BYTES + 1:]:
                    self._responses.remove(resp)
                    self._requests.remove(req)
                    self._nonce = resp_nonce
                    return self.ecu.on_sync(req)
        return []


def session_pair(codec: Codec, keys: KeySet | None = None) -> tuple[SecOC, SecOC]:
    """A plant's and an ECU's SecOC with a session set up between them in memory: the
    handshake's three frames handed over directly (tests, the offline benches)."""
    keys = keys or load_keys()
    plant, ecu = SecOC(codec, keys, "plant"), SecOC(codec, keys, "ecu")
    _, request = plant.start()
    ((_, response),) = ecu.on_sync(request)
    ((_, confirm),) = plant.on_sync(response)
    ecu.on_sync(confirm)
    return plant, ecu


def main(argv: list[str] | None = None) -> int:
    """``python -m dbc.secoc new-keys FILE``: a key file of fresh keys for every sender of opener.dbc."""
    import argparse

    from dbc.codec import default_codec

    ap = argparse.ArgumentParser(prog="python -m dbc.secoc", description="SecOC key files")
    sub = ap.add_subparsers(dest="cmd", required=True)
    nk = sub.add_parser("new-keys", help="write a key file of fresh random keys (mode 0600)")
    nk.add_argument("file", type=Path)
    args = ap.parse_args(argv)
    try:
        new_key_file(args.file, secured_senders(default_codec()))
    except FileExistsError:
        ap.exit(2, f"python -m dbc.secoc: error: {args.file} exists: a key file is never overwritten\n")
    except OSError as exc:
        ap.exit(2, f"python -m dbc.secoc: error: {args.file}: {exc.strerror or exc}\n")
    print(f"wrote {args.file}: keys for {', '.join(secured_senders(default_codec()))}")
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
