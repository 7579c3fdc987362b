"""An XCP-on-CAN slave (ASAM MCD-1 XCP 1.x) for the energy manager's memory image.

    slave = XcpSlave(Layout(cal), EcuBinding(em, assembler.supervisor))
    for payload in slave.command(frame_data): send(XCP_Res, payload)   # between steps
    writes = slave.apply_pending(tick)                                 # before the step of ``tick``
    for payload in slave.sample(tick, inputs, outputs): send(XCP_Res, payload)   # after it

Written here rather than taken from a library: the Python XCP packages on
PyPI (pyxcp) are masters; the open-source slaves (XCPlite, Vector's XCP
basic driver) are C, made for a target's memory, and would put a foreign
runtime into the 10 ms process. The protocol part is small; what matters is
the image (``firmware_py.xcp_image``) and that a step never sees half a value.

What it answers (everything else: ERR_CMD_UNKNOWN, per the standard):

* standard: CONNECT, DISCONNECT, GET_STATUS, SYNCH, GET_COMM_MODE_INFO, GET_ID
  (types 0 and 1: the A2L's name, uploaded through the MTA), SET_MTA, UPLOAD,
  SHORT_UPLOAD; GET_SEED and UNLOCK: CAL/PAG and DAQ are locked at CONNECT,
  the key of a random 16-byte seed is AES-128-CMAC(K_XCP, seed) (docs/xcp.md);
* calibration: DOWNLOAD (at most 6 bytes a command on classical CAN; no block
  mode), and two pages of segment 0: 0 the working page (RAM) and 1 the
  reference page (the calibration files as loaded, read-only): SET_CAL_PAGE,
  GET_CAL_PAGE, COPY_CAL_PAGE (reference -> working), GET_PAG_PROCESSOR_INFO;
* DAQ, dynamic: FREE_DAQ, ALLOC_DAQ, ALLOC_ODT, ALLOC_ODT_ENTRY, SET_DAQ_PTR,
  WRITE_DAQ, SET_DAQ_LIST_MODE, GET_DAQ_LIST_MODE, START_STOP_DAQ_LIST,
  START_STOP_SYNCH, GET_DAQ_PROCESSOR_INFO, GET_DAQ_RESOLUTION_INFO,
  GET_DAQ_EVENT_INFO; one event, the 10 ms step (event 0), sampled after the
  step (consistency EVENT: every ODT of a cycle is of the same step); PIDs
  are absolute ODT numbers; time stamps (the TIMESTAMP mode bit: the step's
  tick after the first ODT's PID, 1 = 10 ms); no STIM.

On CAN FD (``fd=True``, the rig's ``--fd``) a DTO is up to MAX_DTO_FD bytes (an
FD frame of the least valid length, ``dto_frame_length``), so one ODT carries
several signals; commands and their answers stay classic 8-byte frames
(MAX_CTO 8: the ECU's receive path reads classic frames only).

Budgets: DAQ lists that would send more than DAQ_MAX_FRAMES_PER_STEP DTOs a
step or DAQ_MAX_BUS_SHARE of the bus are refused at START; commands above
CMD_RATE_PER_S get ERR_CMD_BUSY once and then no answer.

Refusals: a command of a locked resource ERR_ACCESS_LOCKED; an address outside the image (or a gap between its items)
ERR_ACCESS_DENIED; a read-only item, the reference page, or the measurement
segment ERR_WRITE_PROTECTED; a value outside the A2L's limits (or breaking a
constraint between values) ERR_OUT_OF_RANGE (the safety envelope, firmware_py/calibration.py); any calibration
change while the ECU is in SAFE_STOP ERR_RES_TEMP_NOT_ACCESSIBLE (a write then could change
the very supervision that holds the car at zero torque), except the way back to the
reference page (COPY_CAL_PAGE 1 -> 0, SET_CAL_PAGE to 1), which is always allowed.

A change of what the ECU uses (a completed DOWNLOAD on the page it runs on,
a page switch, a copy onto it) takes effect at the next step, whole, and is
reported once per changed element by ``apply_pending`` (address, symbol, old
and new value, the tick): the record the log keeps and replay applies.
"""

from __future__ import annotations

import hmac
import os
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from dbc.secoc import KeyFileError, keys_for_bus, load_keys
from firmware_py.signals import EcuMode
from firmware_py.xcp_image import CAL_BASE, EPK_ADDR, MEAS_BASE, TYPES, EcuBinding, Item, Layout, check_active

MAX_CTO = 8
MAX_DTO = 8
MAX_DTO_FD = 64
FD_LENGTHS = (8, 12, 16, 20, 24, 32, 48, 64)   # the CAN FD frame lengths above classic's 8
PAGE_WORKING, PAGE_REFERENCE = 0, 1
EVENT_NAME = b"step_10ms"
EVENT_NAME_ADDR = EPK_ADDR + 0x100
MAX_DAQ = 16          # DAQ lists
# ODTs that may be allocated in all: a DAQ configuration's ODTs are its frames per cycle, and
# the budget below lets at most DAQ_MAX_FRAMES_PER_STEP of them out a step; 64 is that times
# a prescaler of about 6 (what ten 4-byte signals need on classical CAN), never 252 ODTs a step.
MAX_ODT_TOTAL = 64
MAX_ENTRIES = 7       # per ODT: a DTO holds 7 bytes after its PID
MAX_ENTRIES_FD = 16   # on CAN FD: 63 bytes after the PID

# DAQ time stamps: the tick of the step sampled (the ECU's own clock: lock-step the plant's tick,
# real time its 10 ms loop's count), unit 1 ms x 10 ticks = 10 ms. Two bytes on classical CAN (a
# FLOAT32 still fits the first ODT beside it; wraps after 655 s, which a master unwraps), four on FD.
TS_UNIT_1MS = 6
TS_TICKS = 10
TS_BYTES, TS_BYTES_FD = 2, 4

# The DAQ budget: what running lists may send, checked at START (a configuration legal list
# by list is refused when the lists together are over it). Frames per 10 ms step (the
# prescaler divides), and the share of the bus: the matrix takes 29.1 % of 500 kbit/s
# (scripts/bus_load.py) and is designed to stay under 35 %, so DAQ gets the 5 % between.
DAQ_MAX_FRAMES_PER_STEP = 10.0
DAQ_MAX_BUS_SHARE = 0.05
# On CAN FD the matrix is the same 29.1 % (classic frames) and the whole bus is to stay under
# 30 %: DAQ gets 0.9 %. Its frames' data phase at the bus's data bit rate (DATA_BITRATE_FD if
# none is named: the usual 2 Mbit/s), the rest at the nominal one.
DAQ_MAX_BUS_SHARE_FD = 0.009
DATA_BITRATE_FD = 2_000_000
STEP_S = 0.01
DTO_BITS = 135        # an 8-byte classical frame, 11-bit id, worst-case stuffing (scripts/bus_load.py)

# The command budget: a master waits for each answer, which in real time comes in the next
# tick's read window, so an honest one sends at most about 100 commands a second; DAQ set-up
# comes in a burst of some 40. Beyond the bucket a command is not executed: the first gets
# ERR_CMD_BUSY (pyxcp waits and repeats), the rest of a flood get nothing (no frame sent for
# a frame received), so a flood costs the ECU its reading only.
CMD_RATE_PER_S = 200.0
CMD_BURST = 64

# Seed & key (resource protection): CAL/PAG and DAQ are locked at CONNECT; the key of a
# 16-byte random seed is AES-128-CMAC(K_XCP, seed), the keys file's XCP entry.
RES_CALPAG, RES_DAQ = 0x01, 0x04
PROTECTED = RES_CALPAG | RES_DAQ
SEED_BYTES = KEY_BYTES = 16
UNLOCK_TRIES = 3      # wrong keys in a row before GET_SEED is refused ...
LOCKOUT_S = 10.0      # ... for this long

# Packet identifiers and error codes (XCP part 2, protocol layer).
RES, ERR = 0xFF, 0xFE
ERR_CMD_SYNCH = 0x00
ERR_CMD_BUSY = 0x10
ERR_DAQ_ACTIVE = 0x11
ERR_CMD_UNKNOWN = 0x20
ERR_CMD_SYNTAX = 0x21
ERR_OUT_OF_RANGE = 0x22
ERR_WRITE_PROTECTED = 0x23
ERR_ACCESS_DENIED = 0x24
ERR_ACCESS_LOCKED = 0x25
ERR_PAGE_NOT_VALID = 0x26
ERR_MODE_NOT_VALID = 0x27
ERR_SEGMENT_NOT_VALID = 0x28
ERR_SEQUENCE = 0x29
ERR_DAQ_CONFIG = 0x2A
ERR_MEMORY_OVERFLOW = 0x30
ERR_RES_TEMP_NOT_ACCESSIBLE = 0x33


class Refused(Exception):  # noqa: N818 - not an error of the slave: its answer, an error packet
    """A command answered with an error packet."""

    def __init__(self, code: int, why: str = "") -> None:
        super().__init__(why)
        self.code = code


@dataclass
class Odt:
    entries: list[list[int]]          # [address, size] (size 0: not yet written)


@dataclass
class DaqList:
    odts: list[Odt] = field(default_factory=list)
    mode: int = 0
    event: int | None = None
    prescaler: int = 1
    priority: int = 0
    selected: bool = False
    running: bool = False
    first_pid: int = 0
    counter: int = 0


def unlock_key(seed: bytes, key: bytes) -> bytes:
    """The UNLOCK key of a seed: AES-128-CMAC(K_XCP, seed), all 16 bytes (what a master computes)."""
    from cryptography.hazmat.primitives import cmac
    from cryptography.hazmat.primitives.ciphers import algorithms

    c = cmac.CMAC(algorithms.AES(key))
    c.update(seed)
    return c.finalize()


class XcpSlave:
    def __init__(self, layout: Layout, binding: EcuBinding | None, key: bytes | None = None,
                 clock: Callable[[], float] = time.monotonic, log: Callable[[str], None] | None = None,
                 bitrate: int = 500_000, fd: bool = False, data_bitrate: int | None = None) -> None:
        """``key``: K_XCP (16 bytes); None: the development keys file's (virtual buses only: the
        process entry point chooses). ``log``: every unlock and refusal, one line each. ``fd``: the
        bus is CAN FD (DTOs up to 64 bytes, at ``data_bitrate`` in the data phase)."""
        if key is None:
            key = load_keys().keys["XCP"]
        if len(key) != KEY_BYTES:
            raise ValueError("K_XCP must be 16 bytes (AES-128)")
        self._key = key
        self.clock = clock
        self.log = log or (lambda s: None)
        self.bitrate = bitrate
        self.fd = fd
        self.data_bitrate = (data_bitrate or DATA_BITRATE_FD) if fd else bitrate
        self.max_dto = MAX_DTO_FD if fd else MAX_DTO
        self.max_entries = MAX_ENTRIES_FD if fd else MAX_ENTRIES
        self.ts_bytes = TS_BYTES_FD if fd else TS_BYTES
        self.daq_max_share = DAQ_MAX_BUS_SHARE_FD if fd else DAQ_MAX_BUS_SHARE
        self.locked = PROTECTED
        self._seed: bytes | None = None        # the seed of the GET_SEED sequence under way
        self._seed_res = 0
        self._seed_sent = 0
        self._key_got: bytearray | None = None
        self._key_len = 0
        self._bad_keys = 0
        self._lockout_until = -1e300
        self._tokens = float(CMD_BURST)
        self._t_tokens = clock()
        self._busy_said = False
        self.dropped = 0                       # commands of a flood not answered
        self._said: dict[str, tuple[float, int]] = {}
        self.layout = layout
        self.binding = binding
        self.reference = bytes(layout.reference)          # page 1: the calibration as loaded
        self.working = bytearray(layout.reference)        # page 0: what DOWNLOAD writes
        self.stage = bytearray(self.working)              # bytes of elements not yet complete
        self.dirty = bytearray(len(self.working))         # 1: a staged byte
        self.meas = bytearray(layout.meas_end - MEAS_BASE)
        self.ids = bytearray(0x200)
        epk = layout.epk.encode()
        self.ids[0:len(epk)] = epk
        self.ids[0x100:0x100 + len(EVENT_NAME)] = EVENT_NAME
        self.epk = epk
        self.ecu_page = self.xcp_page = PAGE_WORKING
        self.ecu_mode = int(EcuMode.INIT)
        self._last: tuple | None = None   # (tick, inputs, outputs) of the last step, not yet in self.meas
        self.connected = False
        self.mta = 0
        self.daq: list[DaqList] = []
        self._alloc = 0                  # 0 freed, 1 DAQ lists, 2 ODTs, 3 entries allocated
        self._ptr: tuple[int, int, int] | None = None
        self._pending_items: dict[str, Item] = {}
        self._pending_writes: list[dict] = []
        self.commands = 0
        self.refused = 0

    # -- pages -------------------------------------------------------------------------
    def _page(self, page: int):
        return self.working if page == PAGE_WORKING else self.reference

    @property
    def effective(self):
        """The page the ECU runs on."""
        return self._page(self.ecu_page)

    # -- the command processor ---------------------------------------------------------
    def event(self, kind: str, text: str) -> None:
        """One line to the log; a kind said more than 5 times a second is summed up instead."""
        now = self.clock()
        t0, n = self._said.get(kind, (now, 0))
        if now - t0 >= 1.0:
            if n > 5:
                self.log(f"{kind}: {n - 5} more in {now - t0:.1f} s")
            t0, n = now, 0
        self._said[kind] = (t0, n + 1)
        if n < 5:
            self.log(text)

    def _admit(self) -> bool | None:
        """True: execute; False: ERR_CMD_BUSY; None: drop (the rest of a flood)."""
        now = self.clock()
        self._tokens = min(float(CMD_BURST), self._tokens + (now - self._t_tokens) * CMD_RATE_PER_S)
        self._t_tokens = now
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            self._busy_said = False
            return True
        self.dropped += 1
        if self._busy_said:
            return None
        self._busy_said = True
        self.event("busy", f"commands above {CMD_RATE_PER_S:g}/s: ERR_CMD_BUSY, the rest dropped")
        return False

    def command(self, data: bytes) -> list[bytes]:
        """The packets that answer one command (none while disconnected, per the standard)."""
        if not data:
            return []
        pid = data[0]
        if not self.connected and pid != 0xFF:
            return []
        admit = self._admit()
        if admit is None:
            return []
        if admit is False:
            return [bytes((ERR, ERR_CMD_BUSY))]
        self.commands += 1
        try:
            handler = _HANDLERS.get(pid)
            if handler is None:
                raise Refused(ERR_CMD_UNKNOWN)
            need = _NEEDS.get(pid, 0)
            if need & self.locked:
                raise Refused(ERR_ACCESS_LOCKED, f"{_NAMES.get(pid, hex(pid))} needs "
                                                 f"{'CAL/PAG' if need == RES_CALPAG else 'DAQ'} unlocked (seed & key)")
            res = handler(self, data)
        except Refused as r:
            self.refused += 1
            if r.code != ERR_CMD_UNKNOWN:
                self.event(f"refused-{r.code:#x}", f"refused {_NAMES.get(pid, hex(pid))}: "
                                                  f"{_ERR_NAMES.get(r.code, hex(r.code))}" + (f" ({r})" if str(r) else ""))
            return [bytes((ERR, r.code))]
        except (IndexError, struct.error):
            self.refused += 1
            return [bytes((ERR, ERR_CMD_SYNTAX))]   # a command shorter than its parameters
        return [res] if isinstance(res, bytes) else res

    def _connect(self, d: bytes) -> bytes:
        if len(d) >= 2 and d[1] not in (0, 1):
            raise Refused(ERR_OUT_OF_RANGE)
        if not self.connected:
            # A new session starts locked. A CONNECT within one (a second node's, or the master's
            # own repeat) changes nothing: XCP on CAN cannot tell two masters apart.
            self.locked = PROTECTED
            self._seed = self._key_got = None
        self.connected = True
        # resources CAL/PAG and DAQ; Intel byte order, byte granularity, optional commands (bit 7)
        return bytes((RES, 0x05, 0x80, MAX_CTO)) + struct.pack("<H", self.max_dto) + bytes((1, 1))

    def _disconnect(self, d: bytes) -> bytes:
        if any(x.running for x in self.daq):
            self.event("disconnect", "DISCONNECT: the running DAQ lists stopped")
        self.connected = False
        self.locked = PROTECTED
        self._seed = self._key_got = None
        self._stop_all()
        self.stage[:] = self.working   # bytes of an element left half-written are dropped
        self.dirty[:] = bytes(len(self.dirty))
        return bytes((RES,))

    def _status(self, d: bytes) -> bytes:
        running = any(x.running for x in self.daq)
        return bytes((RES, 0x40 if running else 0x00, self.locked, 0x00, 0x00, 0x00))

    # -- seed & key --------------------------------------------------------------------
    def _get_seed(self, d: bytes) -> bytes:
        mode, res = d[1], d[2]
        if mode == 0:
            if self.clock() < self._lockout_until:
                raise Refused(ERR_RES_TEMP_NOT_ACCESSIBLE,
                              f"{UNLOCK_TRIES} wrong keys: no seed for {self._lockout_until - self.clock():.0f} s")
            if res not in (RES_CALPAG, RES_DAQ, 0x08, 0x10):
                raise Refused(ERR_OUT_OF_RANGE, "not one resource")
            if not res & self.locked:
                self._seed = None
                return bytes((RES, 0))   # unprotected or unlocked: no seed, as the standard says
            self._seed, self._seed_res, self._seed_sent = os.urandom(SEED_BYTES), res, 0
            self._key_got = None
        elif mode == 1:
            if self._seed is None or self._seed_sent == 0:
                raise Refused(ERR_SEQUENCE, "GET_SEED(remaining) without GET_SEED(first)")
        else:
            raise Refused(ERR_OUT_OF_RANGE)
        left = SEED_BYTES - self._seed_sent
        part = self._seed[self._seed_sent:self._seed_sent + MAX_CTO - 2]
        self._seed_sent += len(part)
        return bytes((RES, left)) + part

    def _unlock(self, d: bytes) -> bytes:
        n = d[1]
        if self._seed is None or self._seed_sent < SEED_BYTES:
            raise Refused(ERR_SEQUENCE, "UNLOCK without the whole seed of a GET_SEED")
        if self._key_got is None:
            if n != KEY_BYTES:
                self._wrong_key("a key of the wrong length")
            self._key_got, self._key_len = bytearray(), n
        elif n != self._key_len - len(self._key_got):
            self._wrong_key("UNLOCK's remaining length does not follow")
        part = bytes(d[2:2 + min(n, MAX_CTO - 2)])
        if len(part) < min(n, MAX_CTO - 2):
            raise Refused(ERR_CMD_SYNTAX)
        self._key_got += part
        if len(self._key_got) < KEY_BYTES:
            return bytes((RES, self.locked))
        seed, got, res = self._seed, bytes(self._key_got), self._seed_res
        self._seed = self._key_got = None      # a seed answers one key only
        if not hmac.compare_digest(got, unlock_key(seed, self._key)):
            self._wrong_key("wrong key")
        self._bad_keys = 0
        self.locked &= ~res
        self.event("unlock", f"unlocked {'CAL/PAG' if res == RES_CALPAG else 'DAQ'}")
        return bytes((RES, self.locked))

    def _wrong_key(self, why: str) -> None:
        """Refused, and the session ends (the standard: ERR_ACCESS_LOCKED, then DISCONNECTED)."""
        self._seed = self._key_got = None
        self._bad_keys += 1
        if self._bad_keys >= UNLOCK_TRIES:
            self._bad_keys = 0
            self._lockout_until = self.clock() + LOCKOUT_S
            self.event("lockout", f"{UNLOCK_TRIES} wrong keys: GET_SEED refused for {LOCKOUT_S:g} s")
        self._stop_all()
        self.connected = False
        self.locked = PROTECTED
        raise Refused(ERR_ACCESS_LOCKED, why)

    def _synch(self, d: bytes) -> bytes:
        raise Refused(ERR_CMD_SYNCH)

    def _comm_mode_info(self, d: bytes) -> bytes:
        return bytes((RES, 0, 0x00, 0, 0, 0, 0, 0x10))

    def _get_id(self, d: bytes) -> bytes:
        kind = d[1]
        n = len(self.epk) if kind in (0, 1) else 0
        self.mta = EPK_ADDR
        return bytes((RES, 0, 0, 0)) + struct.pack("<I", n)

    def _set_mta(self, d: bytes) -> bytes:
        if d[3] != 0:
            raise Refused(ERR_OUT_OF_RANGE, "address extension")
        self.mta = struct.unpack_from("<I", d, 4)[0]
        return bytes((RES,))

    def _read(self, addr: int, n: int) -> bytes:
        if addr >= CAL_BASE and addr + n <= CAL_BASE + len(self.working):
            buf = self._page(self.xcp_page)
            return bytes(buf[addr - CAL_BASE:addr - CAL_BASE + n])
        if addr >= MEAS_BASE and addr + n <= MEAS_BASE + len(self.meas):
            if self._last is not None:
                self.layout.write_measurements(self.meas, *self._last)
                self._last = None
            return bytes(self.meas[addr - MEAS_BASE:addr - MEAS_BASE + n])
        if addr >= EPK_ADDR and addr + n <= EPK_ADDR + len(self.ids):
            return bytes(self.ids[addr - EPK_ADDR:addr - EPK_ADDR + n])
        raise Refused(ERR_ACCESS_DENIED, "outside the image")

    def _upload(self, d: bytes) -> bytes:
        n = d[1]
        if not 1 <= n <= MAX_CTO - 1:
            raise Refused(ERR_OUT_OF_RANGE)
        out = self._read(self.mta, n)
        self.mta += n
        return bytes((RES,)) + out

    def _short_upload(self, d: bytes) -> bytes:
        n = d[1]
        if not 1 <= n <= MAX_CTO - 1 or d[3] != 0:
            raise Refused(ERR_OUT_OF_RANGE)
        addr = struct.unpack_from("<I", d, 4)[0]
        out = self._read(addr, n)
        self.mta = addr + n
        return bytes((RES,)) + out

    def _download(self, d: bytes) -> bytes:
        n = d[1]
        if not 1 <= n <= MAX_CTO - 2 or len(d) < 2 + n:
            raise Refused(ERR_OUT_OF_RANGE if n > MAX_CTO - 2 else ERR_CMD_SYNTAX)
        self.write(self.mta, bytes(d[2:2 + n]))
        self.mta += n
        return bytes((RES,))

    # -- calibration writes ------------------------------------------------------------
    def write(self, addr: int, data: bytes) -> None:
        """DOWNLOAD's work: stage the bytes; commit every element they complete, or refuse them all."""
        n = len(data)
        lay = self.layout
        if not (addr >= CAL_BASE and addr + n <= CAL_BASE + len(self.working)):
            if MEAS_BASE <= addr < MEAS_BASE + len(self.meas) or EPK_ADDR <= addr < EPK_ADDR + len(self.ids):
                raise Refused(ERR_WRITE_PROTECTED, "a measurement or identification")
            raise Refused(ERR_ACCESS_DENIED, "outside the image")
        if self.xcp_page != PAGE_WORKING:
            raise Refused(ERR_WRITE_PROTECTED, "the reference page is read-only")
        if self.ecu_mode == EcuMode.SAFE_STOP and self.ecu_page == PAGE_WORKING:
            raise Refused(ERR_RES_TEMP_NOT_ACCESSIBLE, "SAFE_STOP")   # (onto the page the ECU runs on)
        items: list[Item] = []
        a = addr
        while a < addr + n:      # every byte inside a writable item
            it = lay.cal_item_at(a)
            if it is None:
                raise Refused(ERR_ACCESS_DENIED, "a gap between items")
            if not it.writable:
                raise Refused(ERR_WRITE_PROTECTED, f"{it.name} is read-only")
            items.append(it)
            a = it.address + it.size
        o = addr - CAL_BASE
        old_stage, old_dirty = bytes(self.stage[o:o + n]), bytes(self.dirty[o:o + n])
        self.stage[o:o + n] = data
        self.dirty[o:o + n] = b"\x01" * n
        complete: list[tuple[Item, int, int]] = []   # (item, first element, last element + 1)
        for it in items:
            es = it.esize
            lo = max(addr, it.address)
            hi = min(addr + n, it.address + it.size)
            e0, e1 = (lo - it.address) // es, (hi - it.address + es - 1) // es
            done = [e for e in range(e0, e1) if all(self.dirty[it.address - CAL_BASE + e * es:
                                                               it.address - CAL_BASE + (e + 1) * es])]
            if done:
                complete.append((it, done[0], done[-1] + 1))
        try:
            self._check(complete)
        except Refused:
            # Refused whole: this command's bytes and the earlier ones of the elements it completed
            # (a later write of the last bytes must not complete a value from the refused one's first).
            self.stage[o:o + n], self.dirty[o:o + n] = old_stage, old_dirty
            for it, e0, e1 in complete:
                s0, s1 = it.address - CAL_BASE + e0 * it.esize, it.address - CAL_BASE + e1 * it.esize
                self.stage[s0:s1] = self.working[s0:s1]
                self.dirty[s0:s1] = bytes(s1 - s0)
            raise
        lo = min(it.address for it, _, _ in complete) - CAL_BASE if complete else 0
        hi = max(it.address + it.size for it, _, _ in complete) - CAL_BASE if complete else 0
        before = bytes(self.working[lo:hi]) if self.ecu_page == PAGE_WORKING else None
        for it, e0, e1 in complete:
            s0, s1 = it.address - CAL_BASE + e0 * it.esize, it.address - CAL_BASE + e1 * it.esize
            self.working[s0:s1] = self.stage[s0:s1]
            self.dirty[s0:s1] = bytes(s1 - s0)
        if before is not None:
            for it, e0, e1 in complete:
                self._note(it, before, e0, e1, lo)

    def _check(self, complete: list[tuple[Item, int, int]]) -> None:
        """The values an element completes: within the A2L's limits, and their group still consistent."""
        if not complete:
            return
        trial = bytearray(self.working)
        groups = set()
        for it, e0, e1 in complete:
            s0, s1 = it.address - CAL_BASE + e0 * it.esize, it.address - CAL_BASE + e1 * it.esize
            trial[s0:s1] = self.stage[s0:s1]
            v = np.frombuffer(bytes(trial[s0:s1]), dtype=TYPES[it.dtype][0]).astype(float)
            if not np.all(np.isfinite(v)) or np.any(v < it.lo) or np.any(v > it.hi):
                raise Refused(ERR_OUT_OF_RANGE, f"{it.name} outside [{it.lo:g}, {it.hi:g}]")
            if it.name == "strategy.active" and self.binding is not None:
                why = check_active(self.binding, v)
                if why:
                    raise Refused(ERR_OUT_OF_RANGE, why)
            if it.group:
                groups.add(it.group)
        for g in groups:
            why = self.layout.check_group(g, trial)
            if why:
                raise Refused(ERR_OUT_OF_RANGE, why)

    def _note(self, it: Item, before, e0: int, e1: int, base: int = 0) -> None:
        """Elements [e0, e1) of ``it`` may have changed on the ECU's page (``before`` holds the page's
        bytes from offset ``base`` before the change): queue them for the next step."""
        after = self.effective
        es, dt = it.esize, TYPES[it.dtype][0]
        for e in range(e0, e1):
            s = it.address - CAL_BASE + e * es
            old, new = bytes(before[s - base:s - base + es]), bytes(after[s:s + es])
            if old == new:
                continue
            self._pending_items[it.name] = it
            self._pending_writes.append({
                "address": it.address + e * es, "symbol": it.element_name(e),
                "old": float(np.frombuffer(old, dt)[0]), "new": float(np.frombuffer(new, dt)[0]), "data": new.hex()})

    def _note_all(self, before: bytes) -> None:
        """After a page switch or copy: every element that differs between ``before`` and now."""
        a = np.frombuffer(before, np.uint8)
        b = np.frombuffer(bytes(self.effective), np.uint8)
        diff = np.flatnonzero(a != b)
        seen: set[tuple[str, int]] = set()
        for off in diff.tolist():
            it = self.layout.cal_item_at(CAL_BASE + off)
            if it is None:
                continue
            e = (CAL_BASE + off - it.address) // it.esize
            if (it.name, e) not in seen:
                seen.add((it.name, e))
                self._note(it, before, e, e + 1)

    def inject(self, address: int, data: bytes) -> None:
        """A recorded change (replay): one whole element onto the page the ECU runs on, within its
        limits, applied at the next step; ValueError (one line) for anything else."""
        it = self.layout.cal_item_at(address)
        if it is None or (address - it.address) % it.esize or len(data) != it.esize:
            raise ValueError(f"{address:#x} (+{len(data)} bytes) is not a calibration element of this image")
        if not it.writable:
            raise ValueError(f"{it.name} is read-only")
        o, e = address - CAL_BASE, (address - it.address) // it.esize
        saved = bytes(self.stage[o:o + len(data)])
        self.stage[o:o + len(data)] = data
        try:
            self._check([(it, e, e + 1)])
        except Refused as r:
            self.stage[o:o + len(data)] = saved
            raise ValueError(f"{r} (got {float(np.frombuffer(data, TYPES[it.dtype][0])[0]):g})") from None
        if self.ecu_page != PAGE_WORKING:
            raise ValueError("a recorded change while the ECU runs on the reference page")
        before = bytes(self.working[o:o + len(data)])
        self.working[o:o + len(data)] = data
        self._note(it, before, e, e + 1, o)

    def apply_pending(self, tick: int) -> list[dict]:
        """Before the step of ``tick``: hand every changed item to the ECU; the change records."""
        if not self._pending_items:
            return []
        buf = self.effective
        if self.binding is not None:
            for it in self._pending_items.values():
                if it.apply is not None:   # (every writable item has its apply)
                    it.apply(self.binding, self.layout.value(buf, it))
        recs = self._pending_writes
        for r in recs:
            r["tick"] = tick
        self._pending_items, self._pending_writes = {}, []
        return recs

    def differences(self) -> list[dict]:
        """Every element the ECU's page holds that differs from the reference (a new run's log starts with them)."""
        saved = self._pending_items, self._pending_writes
        self._pending_items, self._pending_writes = {}, []
        self._note_all(self.reference)
        out = self._pending_writes
        self._pending_items, self._pending_writes = saved
        return out

    # -- calibration pages -------------------------------------------------------------
    def _set_cal_page(self, d: bytes) -> bytes:
        mode, seg, page = d[1], d[2], d[3]
        if mode & 0x7C or not mode & 0x03:
            raise Refused(ERR_MODE_NOT_VALID)
        if seg != 0 and not mode & 0x80:
            raise Refused(ERR_SEGMENT_NOT_VALID)
        if page not in (PAGE_WORKING, PAGE_REFERENCE):
            raise Refused(ERR_PAGE_NOT_VALID)
        if mode & 0x01 and page != self.ecu_page:
            # In SAFE_STOP the ECU may go to the reference page (the shipped, checked calibration),
            # never from it to a page written since.
            if self.ecu_mode == EcuMode.SAFE_STOP and page != PAGE_REFERENCE:
                raise Refused(ERR_RES_TEMP_NOT_ACCESSIBLE, "SAFE_STOP")
            before = bytes(self.effective)
            self.ecu_page = page
            self._note_all(before)
        if mode & 0x02:
            self.xcp_page = page
        return bytes((RES,))

    def _get_cal_page(self, d: bytes) -> bytes:
        mode, seg = d[1], d[2]
        if mode not in (0x01, 0x02):
            raise Refused(ERR_MODE_NOT_VALID)
        if seg != 0:
            raise Refused(ERR_SEGMENT_NOT_VALID)
        return bytes((RES, 0, 0, self.ecu_page if mode == 0x01 else self.xcp_page))

    def _copy_cal_page(self, d: bytes) -> bytes:
        ss, sp, ds, dp = d[1], d[2], d[3], d[4]
        if ss != 0 or ds != 0:
            raise Refused(ERR_SEGMENT_NOT_VALID)
        if sp not in (0, 1) or dp not in (0, 1):
            raise Refused(ERR_PAGE_NOT_VALID)
        if dp == PAGE_REFERENCE:
            raise Refused(ERR_WRITE_PROTECTED, "the reference page is read-only")
        if sp == dp:
            return bytes((RES,))
        # Reference -> working is allowed in SAFE_STOP too: it returns to the shipped, checked
        # calibration, the engineer's way back from a write that stopped the car.
        before = bytes(self.effective)
        self.working[:] = self.reference
        self.stage[:] = self.reference
        self.dirty[:] = bytes(len(self.dirty))
        self._note_all(before)
        return bytes((RES,))

    def _pag_info(self, d: bytes) -> bytes:
        return bytes((RES, 1, 0x00))

    # -- DAQ ---------------------------------------------------------------------------
    def _stop_all(self) -> None:
        for x in self.daq:
            x.running = x.selected = False

    def _daq_list(self, d: bytes, at: int = 2) -> DaqList:
        i = struct.unpack_from("<H", d, at)[0]
        if i >= len(self.daq):
            raise Refused(ERR_OUT_OF_RANGE, "no such DAQ list")
        return self.daq[i]

    def _daq_idle(self) -> None:
        if any(x.running for x in self.daq):
            raise Refused(ERR_DAQ_ACTIVE)

    def _free_daq(self, d: bytes) -> bytes:
        self._daq_idle()
        self.daq, self._alloc, self._ptr = [], 0, None
        return bytes((RES,))

    def _alloc_daq(self, d: bytes) -> bytes:
        self._daq_idle()
        n = struct.unpack_from("<H", d, 2)[0]
        if self._alloc != 0:
            raise Refused(ERR_SEQUENCE)
        if n > MAX_DAQ:
            raise Refused(ERR_MEMORY_OVERFLOW)
        self.daq = [DaqList() for _ in range(n)]
        self._alloc = 1
        return bytes((RES,))

    def _alloc_odt(self, d: bytes) -> bytes:
        self._daq_idle()
        dl = self._daq_list(d)
        n = d[4]
        if self._alloc not in (1, 2):
            raise Refused(ERR_SEQUENCE)
        if sum(len(x.odts) for x in self.daq) + n > MAX_ODT_TOTAL:
            raise Refused(ERR_MEMORY_OVERFLOW)
        dl.odts += [Odt([]) for _ in range(n)]
        self._alloc = 2
        return bytes((RES,))

    def _alloc_odt_entry(self, d: bytes) -> bytes:
        self._daq_idle()
        dl = self._daq_list(d)
        odt, n = d[4], d[5]
        if self._alloc not in (2, 3):
            raise Refused(ERR_SEQUENCE)
        if odt >= len(dl.odts):
            raise Refused(ERR_OUT_OF_RANGE, "no such ODT")
        if n > self.max_entries:
            raise Refused(ERR_MEMORY_OVERFLOW)
        dl.odts[odt].entries = [[0, 0] for _ in range(n)]
        self._alloc = 3
        return bytes((RES,))

    def _set_daq_ptr(self, d: bytes) -> bytes:
        dl = self._daq_list(d)
        odt, entry = d[4], d[5]
        if dl.running:
            raise Refused(ERR_DAQ_ACTIVE)
        if odt >= len(dl.odts) or entry >= len(dl.odts[odt].entries):
            raise Refused(ERR_OUT_OF_RANGE, "no such ODT entry")
        self._ptr = (struct.unpack_from("<H", d, 2)[0], odt, entry)
        return bytes((RES,))

    def _write_daq(self, d: bytes) -> bytes:
        bit, size, ext = d[1], d[2], d[3]
        addr = struct.unpack_from("<I", d, 4)[0]
        if self._ptr is None:
            raise Refused(ERR_SEQUENCE, "no DAQ pointer")
        i, odt, entry = self._ptr
        o = self.daq[i].odts[odt]
        if entry >= len(o.entries):
            raise Refused(ERR_OUT_OF_RANGE, "past the ODT's last entry")
        if bit != 0xFF or ext != 0 or not 1 <= size <= self.max_dto - 1:
            raise Refused(ERR_OUT_OF_RANGE)
        others = sum(s for j, (_, s) in enumerate(o.entries) if j != entry)
        if others + size > self.max_dto - 1:
            raise Refused(ERR_DAQ_CONFIG, "the ODT would not fit a DTO")
        self._read(addr, size)   # a readable address, or ERR_ACCESS_DENIED
        o.entries[entry] = [addr, size]
        self._ptr = (i, odt, entry + 1)
        return bytes((RES,))

    def _set_daq_list_mode(self, d: bytes) -> bytes:
        mode = d[1]
        dl = self._daq_list(d)
        event = struct.unpack_from("<H", d, 4)[0]
        prescaler, priority = d[6], d[7]
        if dl.running:
            raise Refused(ERR_DAQ_ACTIVE)
        if mode & 0x02 or mode & 0x20:   # STIM, PID off: not supported
            raise Refused(ERR_MODE_NOT_VALID)
        if event != 0 or prescaler < 1:
            raise Refused(ERR_OUT_OF_RANGE)
        dl.mode, dl.event, dl.prescaler, dl.priority = mode, event, prescaler, priority
        return bytes((RES,))

    def _get_daq_list_mode(self, d: bytes) -> bytes:
        dl = self._daq_list(d)
        mode = (0x40 if dl.running else 0) | (0x01 if dl.selected else 0) | (dl.mode & 0x1C)
        return bytes((RES, mode, 0, 0)) + struct.pack("<H", dl.event or 0) + bytes((dl.prescaler, dl.priority))

    def _pids(self) -> None:
        pid = 0
        for x in self.daq:
            x.first_pid = pid
            pid += len(x.odts)

    def _start_stop_daq_list(self, d: bytes) -> bytes:
        mode = d[1]
        dl = self._daq_list(d)
        if mode not in (0, 1, 2):
            raise Refused(ERR_MODE_NOT_VALID)
        if mode in (1, 2):
            if dl.event is None or not dl.odts or any(s == 0 for o in dl.odts for _, s in o.entries) \
                    or any(not o.entries for o in dl.odts):
                raise Refused(ERR_DAQ_CONFIG, "DAQ list not configured")
            if self._dto_sizes(dl)[0] > self.max_dto:
                raise Refused(ERR_DAQ_CONFIG, f"the first ODT and its {self.ts_bytes}-byte time stamp do not fit "
                                              f"a {self.max_dto}-byte DTO")
        self._pids()
        if mode == 1:
            self._check_budget([x for x in self.daq if x.running or x is dl])
        if mode == 0:
            dl.running = False
        elif mode == 1:
            dl.running, dl.counter = True, 0
        else:
            dl.selected = True
        return bytes((RES, dl.first_pid))

    def _start_stop_synch(self, d: bytes) -> bytes:
        mode = d[1]
        if mode == 0:
            self._stop_all()
        elif mode in (1, 2):
            if mode == 1:
                self._check_budget([x for x in self.daq if x.running or x.selected])
            for x in self.daq:
                if x.selected:
                    x.running, x.counter = mode == 1, 0
                    x.selected = False
        else:
            raise Refused(ERR_MODE_NOT_VALID)
        return bytes((RES,))

    def _dto_sizes(self, x: DaqList) -> list[int]:
        """The bytes of each DTO of a list: PID, the time stamp in the first where asked, the entries."""
        return [1 + (self.ts_bytes if j == 0 and x.mode & 0x10 else 0) + sum(s for _, s in o.entries)
                for j, o in enumerate(x.odts)]

    def frame_bits(self, n: int) -> float:
        """A DTO of ``n`` bytes on this bus, in bit times of the nominal bit rate (worst-case stuffing)."""
        if not self.fd:
            return float(DTO_BITS)
        return fd_frame_bits(dto_frame_length(n, True), self.bitrate, self.data_bitrate)

    def daq_load(self, lists: list[DaqList]) -> tuple[float, float]:
        """(frames per step, share of the bus) that ``lists`` send running together."""
        frames = sum(len(x.odts) / max(1, x.prescaler) for x in lists)
        bits = sum(sum(self.frame_bits(n) for n in self._dto_sizes(x)) / max(1, x.prescaler) for x in lists)
        return frames, bits / STEP_S / self.bitrate

    def _check_budget(self, lists: list[DaqList]) -> None:
        frames, share = self.daq_load(lists)
        if frames > DAQ_MAX_FRAMES_PER_STEP or share > self.daq_max_share:
            raise Refused(ERR_OUT_OF_RANGE, f"DAQ over budget: {frames:.2f} frames a step, {100 * share:.1f} % of the "
                                            f"bus (at most {DAQ_MAX_FRAMES_PER_STEP:g} and {100 * self.daq_max_share:g} %: "
                                            "a larger prescaler, or fewer signals)")

    def _daq_processor_info(self, d: bytes) -> bytes:
        # dynamic configuration, prescaler, TIMESTAMP_SUPPORTED; absolute ODT numbers as PIDs
        return bytes((RES, 0x13)) + struct.pack("<HH", MAX_DAQ, 1) + bytes((0, 0x00))

    def _daq_resolution_info(self, d: bytes) -> bytes:
        # granularity and max entry size (DAQ, STIM); time stamp: size and unit (not fixed), ticks a unit
        return bytes((RES, 1, self.max_dto - 1, 1, 0, self.ts_bytes | TS_UNIT_1MS << 4)) + struct.pack("<H", TS_TICKS)

    def _daq_event_info(self, d: bytes) -> bytes:
        if struct.unpack_from("<H", d, 2)[0] != 0:
            raise Refused(ERR_OUT_OF_RANGE, "no such event")
        self.mta = EVENT_NAME_ADDR
        # DAQ direction, consistency EVENT; any number of lists; 10 x 1 ms; priority 0
        return bytes((RES, 0x84, 0xFF, len(EVENT_NAME), 10, 6, 0))

    # -- the 10 ms event ---------------------------------------------------------------
    def sample(self, tick: int, inp, out) -> list[bytes]:
        """After the step of ``tick``: the measurement segment, and the DTOs of every running list."""
        self.ecu_mode = int(out.ecu_mode)
        self._last = (tick, inp, out)   # the segment is written when something reads it (no cost unread)
        dtos: list[bytes] = []
        for x in self.daq:
            if not x.running:
                continue
            x.counter += 1
            if (x.counter - 1) % x.prescaler:
                continue
            for j, o in enumerate(x.odts):
                head = bytes((x.first_pid + j,))
                if j == 0 and x.mode & 0x10:
                    head += (tick % (1 << 8 * self.ts_bytes)).to_bytes(self.ts_bytes, "little")
                dtos.append(head + b"".join(self._read(a, s) for a, s in o.entries))
        return dtos

    def dto_frame(self, payload: bytes) -> bytes:
        """A DTO padded with 0 to its frame: 8 bytes on classical CAN, the least FD length on FD."""
        return payload.ljust(dto_frame_length(len(payload), self.fd), b"\x00")


def dto_frame_length(n: int, fd: bool) -> int:
    """The frame length a packet of ``n`` bytes is padded to: 8 (classical CAN, and FD up to 8), else the
    least CAN FD length that holds it."""
    if not fd or n <= 8:
        return 8
    return next(x for x in FD_LENGTHS if x >= n)


def fd_frame_bits(n: int, bitrate: int, data_bitrate: int) -> float:
    """A CAN FD frame of ``n`` data bytes (11-bit id, bit-rate switch), worst-case stuffing, in bit times of
    the nominal ``bitrate``: SOF to BRS (17 bits, stuffed) and ACK to the interframe space (12) nominal; ESI,
    DLC and data (stuffed), the stuff count (4) and CRC (17 up to 16 bytes, else 21) with their fixed stuff
    bits, and the CRC delimiter at ``data_bitrate``."""
    arb = 17 + (17 - 1) // 4 + 12
    dyn = 5 + 8 * n
    crc = 17 if n <= 16 else 21
    data = dyn + (dyn - 1) // 4 + 4 + crc + (4 + crc + 3) // 4 + 1
    return arb + data * bitrate / data_bitrate


def load_xcp_key(keys_path, bus_cfg: dict | None) -> bytes:
    """K_XCP: the XCP entry of ``--keys FILE``, or of the development keys on a virtual bus
    (dbc.secoc.keys_for_bus's rule); KeyFileError in one line."""
    keys = keys_for_bus(keys_path, bus_cfg)
    if "XCP" not in keys.keys:
        raise KeyFileError(f"{keys.source}: no XCP key in [keys] (XCP = \"32 hex digits\": the key of XCP's "
                           "seed & key, docs/xcp.md)")
    return keys.keys["XCP"]


def xcp_connection_line(head: str, cfg: dict | None, codec, slave: XcpSlave) -> str:
    """What a master needs to reach this slave, in one line for stderr."""
    iface = (cfg or {}).get("interface", "virtual")
    chan = (cfg or {}).get("channel", "")
    line = (f"{head}: -i {iface} -c {chan} (bitrate {int((cfg or {}).get('bitrate') or 500_000)}), commands on "
            f"0x{codec['XCP_Cmd'].frame_id:X}, answers on 0x{codec['XCP_Res'].frame_id:X}, MAX_CTO {MAX_CTO} MAX_DTO "
            f"{slave.max_dto}{' (CAN FD DTOs)' if slave.fd else ''}; A2L: opener a2l {slave.layout.a2l_name}.a2l (EPK {slave.layout.epk}); seed & key "
            "AES-128-CMAC with the keys file's XCP key")
    if cfg is None or iface == "virtual":
        line += ("; this bus is inside this process, no external master can reach it: run with -i udp_multicast "
                 "(scripts/xcp_rig.sh) or -i socketcan -c vcan0")
    return line


def ecu_slave(em, key: bytes | None = None, **kw) -> XcpSlave:
    """The slave of an EnergyManager: its image (the design it runs as strategy.active) bound to it.
    The runtime hands the binding its input supervisor at each run's start."""
    return XcpSlave(Layout(em.cal, em.design.name), EcuBinding(em), key, **kw)


_HANDLERS = {
    0xFF: XcpSlave._connect, 0xFE: XcpSlave._disconnect, 0xFD: XcpSlave._status, 0xFC: XcpSlave._synch,
    0xFB: XcpSlave._comm_mode_info, 0xFA: XcpSlave._get_id, 0xF6: XcpSlave._set_mta, 0xF5: XcpSlave._upload,
    0xF4: XcpSlave._short_upload, 0xF0: XcpSlave._download, 0xEB: XcpSlave._set_cal_page,
    0xEA: XcpSlave._get_cal_page, 0xE9: XcpSlave._pag_info, 0xE4: XcpSlave._copy_cal_page,
    0xE2: XcpSlave._set_daq_ptr, 0xE1: XcpSlave._write_daq, 0xE0: XcpSlave._set_daq_list_mode,
    0xDF: XcpSlave._get_daq_list_mode, 0xDE: XcpSlave._start_stop_daq_list, 0xDD: XcpSlave._start_stop_synch,
    0xDA: XcpSlave._daq_processor_info, 0xD9: XcpSlave._daq_resolution_info, 0xD7: XcpSlave._daq_event_info,
    0xD6: XcpSlave._free_daq, 0xD5: XcpSlave._alloc_daq, 0xD4: XcpSlave._alloc_odt, 0xD3: XcpSlave._alloc_odt_entry,
    0xF8: XcpSlave._get_seed, 0xF7: XcpSlave._unlock,
}
# The resource a command needs unlocked. Reading (UPLOAD, GET_ID, GET_CAL_PAGE, the info
# commands) is open: the EPK check and the values before a write need no key.
_NEEDS = {0xF0: RES_CALPAG, 0xEB: RES_CALPAG, 0xE4: RES_CALPAG,
          **dict.fromkeys((226, 225, 224, 222, 221, 214, 213, 212, 211), RES_DAQ)}
_NAMES = {0xF0: "DOWNLOAD", 0xEB: "SET_CAL_PAGE", 0xE4: "COPY_CAL_PAGE", 0xE2: "SET_DAQ_PTR", 0xE1: "WRITE_DAQ",
          0xE0: "SET_DAQ_LIST_MODE", 0xDE: "START_STOP_DAQ_LIST", 0xDD: "START_STOP_SYNCH", 0xD6: "FREE_DAQ",
          0xD5: "ALLOC_DAQ", 0xD4: "ALLOC_ODT", 0xD3: "ALLOC_ODT_ENTRY", 0xF8: "GET_SEED", 0xF7: "UNLOCK",
          0xF6: "SET_MTA", 0xF5: "UPLOAD", 0xF4: "SHORT_UPLOAD", 0xFF: "CONNECT"}
_ERR_NAMES = {ERR_OUT_OF_RANGE: "ERR_OUT_OF_RANGE", ERR_WRITE_PROTECTED: "ERR_WRITE_PROTECTED",
              ERR_ACCESS_DENIED: "ERR_ACCESS_DENIED", ERR_ACCESS_LOCKED: "ERR_ACCESS_LOCKED",
              ERR_RES_TEMP_NOT_ACCESSIBLE: "ERR_RES_TEMP_NOT_ACCESSIBLE", ERR_SEQUENCE: "ERR_SEQUENCE",
              ERR_DAQ_CONFIG: "ERR_DAQ_CONFIG", ERR_MEMORY_OVERFLOW: "ERR_MEMORY_OVERFLOW", ERR_CMD_SYNTAX: "ERR_CMD_SYNTAX"}
