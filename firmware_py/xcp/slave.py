"""An XCP-on-CAN slave (ASAM MCD-1 XCP 1.x) for the energy manager's memory image.

    slave = XcpSlave(Layout(cal), EcuBinding(em, assembler.supervisor))
    for payload in slave.command(frame_data): send(XCP_Res, payload)   # between steps
    writes = slave.apply_pending(tick)                                 # before the step of ``tick``
    for payload in slave.sample(tick, inputs, outputs): send(XCP_Res, payload)   # after it

Written here rather than taken from a library: the Python XCP packages on
PyPI (pyxcp) are masters; the open-source slaves (XCPlite, Vector's XCP
basic driver) are C, made for a target's memory, and would put a foreign
runtime into the 10 ms process. The protocol part is small; what matters is
the image (``firmware_py.xcp.image``) and that a step never sees half a value.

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
constraint between values) ERR_OUT_OF_RANGE (the safety envelope, firmware_py/core/calibration.py); any calibration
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

from dbc.bus.keys import keys_for_bus, load_keys
from dbc.secoc import KeyFileError
from firmware_py.core.signals import EcuMode
from firmware_py.xcp.daq import DaqLists
from firmware_py.xcp.image import CAL_BASE, EPK_ADDR, MEAS_BASE, EcuBinding, Item, Layout
from firmware_py.xcp.pages import CalPages
from firmware_py.xcp.protocol import (
    CMD_BURST,
    CMD_RATE_PER_S,
    DAQ_MAX_BUS_SHARE,
    DAQ_MAX_BUS_SHARE_FD,
    DATA_BITRATE_FD,
    ERR,
    ERR_ACCESS_DENIED,
    ERR_ACCESS_LOCKED,
    ERR_CMD_BUSY,
    ERR_CMD_SYNCH,
    ERR_CMD_SYNTAX,
    ERR_CMD_UNKNOWN,
    ERR_DAQ_CONFIG,
    ERR_MEMORY_OVERFLOW,
    ERR_OUT_OF_RANGE,
    ERR_RES_TEMP_NOT_ACCESSIBLE,
    ERR_SEQUENCE,
    ERR_WRITE_PROTECTED,
    EVENT_NAME,
    KEY_BYTES,
    LOCKOUT_S,
    MAX_CTO,
    MAX_DTO,
    MAX_DTO_FD,
    MAX_ENTRIES,
    MAX_ENTRIES_FD,
    PAGE_WORKING,
    PROTECTED,
    RES,
    RES_CALPAG,
    RES_DAQ,
    SEED_BYTES,
    TS_BYTES,
    TS_BYTES_FD,
    UNLOCK_TRIES,
    DaqList,
    Refused,
    unlock_key,
)


class XcpSlave(CalPages, DaqLists):
    """The slave: sessions, seed & key, the command processor and memory reads; its pages are
    ``CalPages``'s, its DAQ lists ``DaqLists``'s."""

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



def load_xcp_key(keys_path, bus_cfg: dict | None) -> bytes:
    """K_XCP: the XCP entry of ``--keys FILE``, or of the development keys on a virtual bus
    (dbc.bus.keys.keys_for_bus's rule); KeyFileError in one line."""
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
