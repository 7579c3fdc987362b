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
  SHORT_UPLOAD; no seed & key (the rig's XCP is off unless asked for,
  docs/xcp.md);
* calibration: DOWNLOAD (at most 6 bytes a command on classical CAN; no block
  mode), and two pages of segment 0: 0 the working page (RAM) and 1 the
  reference page (the calibration files as loaded, read-only): SET_CAL_PAGE,
  GET_CAL_PAGE, COPY_CAL_PAGE (reference -> working), GET_PAG_PROCESSOR_INFO;
* DAQ, dynamic: FREE_DAQ, ALLOC_DAQ, ALLOC_ODT, ALLOC_ODT_ENTRY, SET_DAQ_PTR,
  WRITE_DAQ, SET_DAQ_LIST_MODE, GET_DAQ_LIST_MODE, START_STOP_DAQ_LIST,
  START_STOP_SYNCH, GET_DAQ_PROCESSOR_INFO, GET_DAQ_RESOLUTION_INFO,
  GET_DAQ_EVENT_INFO; one event, the 10 ms step (event 0), sampled after the
  step (consistency EVENT: every ODT of a cycle is of the same step); PIDs
  are absolute ODT numbers; no time stamps, no STIM.

Refusals: an address outside the image (or a gap between its items)
ERR_ACCESS_DENIED; a read-only item, the reference page, or the measurement
segment ERR_WRITE_PROTECTED; a value outside the A2L's limits (or breaking a
constraint between values) ERR_OUT_OF_RANGE; any calibration change while the
ECU is in SAFE_STOP ERR_RES_TEMP_NOT_ACCESSIBLE: a write then could change
the very supervision that holds the car at zero torque.

A change of what the ECU uses (a completed DOWNLOAD on the page it runs on,
a page switch, a copy onto it) takes effect at the next step, whole, and is
reported once per changed element by ``apply_pending`` (address, symbol, old
and new value, the tick): the record the log keeps and replay applies.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

import numpy as np

from firmware_py.signals import EcuMode
from firmware_py.xcp_image import CAL_BASE, EPK_ADDR, MEAS_BASE, TYPES, EcuBinding, Item, Layout, check_active

MAX_CTO = 8
MAX_DTO = 8
PAGE_WORKING, PAGE_REFERENCE = 0, 1
EVENT_NAME = b"step_10ms"
EVENT_NAME_ADDR = EPK_ADDR + 0x100
MAX_DAQ = 16          # DAQ lists
MAX_ODT_TOTAL = 252   # PIDs 0x00..0xFB (0xFC.. are the response and error packets)
MAX_ENTRIES = 7       # per ODT: a DTO holds 7 bytes after its PID

# Packet identifiers and error codes (XCP part 2, protocol layer).
RES, ERR = 0xFF, 0xFE
ERR_CMD_SYNCH = 0x00
ERR_DAQ_ACTIVE = 0x11
ERR_CMD_UNKNOWN = 0x20
ERR_CMD_SYNTAX = 0x21
ERR_OUT_OF_RANGE = 0x22
ERR_WRITE_PROTECTED = 0x23
ERR_ACCESS_DENIED = 0x24
ERR_PAGE_NOT_VALID = 0x26
ERR_MODE_NOT_VALID = 0x27
ERR_SEGMENT_NOT_VALID = 0x28
ERR_SEQUENCE = 0x29
ERR_DAQ_CONFIG = 0x2A
ERR_MEMORY_OVERFLOW = 0x30
ERR_RES_TEMP_NOT_ACCESSIBLE = 0x33


class Refused(Exception):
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


class XcpSlave:
    def __init__(self, layout: Layout, binding: EcuBinding | None) -> None:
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
    def command(self, data: bytes) -> list[bytes]:
        """The packets that answer one command (none while disconnected, per the standard)."""
        if not data:
            return []
        pid = data[0]
        if not self.connected and pid != 0xFF:
            return []
        self.commands += 1
        try:
            handler = _HANDLERS.get(pid)
            if handler is None:
                raise Refused(ERR_CMD_UNKNOWN)
            res = handler(self, data)
        except Refused as r:
            self.refused += 1
            return [bytes((ERR, r.code))]
        except (IndexError, struct.error):
            self.refused += 1
            return [bytes((ERR, ERR_CMD_SYNTAX))]   # a command shorter than its parameters
        return [res] if isinstance(res, bytes) else res

    def _connect(self, d: bytes) -> bytes:
        if len(d) >= 2 and d[1] not in (0, 1):
            raise Refused(ERR_OUT_OF_RANGE)
        self.connected = True
        # resources CAL/PAG and DAQ; Intel byte order, byte granularity, optional commands (bit 7)
        return bytes((RES, 0x05, 0x80, MAX_CTO)) + struct.pack("<H", MAX_DTO) + bytes((1, 1))

    def _disconnect(self, d: bytes) -> bytes:
        self.connected = False
        self._stop_all()
        self.stage[:] = self.working   # bytes of an element left half-written are dropped
        self.dirty[:] = bytes(len(self.dirty))
        return bytes((RES,))

    def _status(self, d: bytes) -> bytes:
        running = any(x.running for x in self.daq)
        return bytes((RES, 0x40 if running else 0x00, 0x00, 0x00, 0x00, 0x00))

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
        if CAL_BASE <= addr and addr + n <= CAL_BASE + len(self.working):
            buf = self._page(self.xcp_page)
            return bytes(buf[addr - CAL_BASE:addr - CAL_BASE + n])
        if MEAS_BASE <= addr and addr + n <= MEAS_BASE + len(self.meas):
            if self._last is not None:
                self.layout.write_measurements(self.meas, *self._last)
                self._last = None
            return bytes(self.meas[addr - MEAS_BASE:addr - MEAS_BASE + n])
        if EPK_ADDR <= addr and addr + n <= EPK_ADDR + len(self.ids):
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
        if not (CAL_BASE <= addr and addr + n <= CAL_BASE + len(self.working)):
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
            if self.ecu_mode == EcuMode.SAFE_STOP:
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
        if self.ecu_page == PAGE_WORKING and self.ecu_mode == EcuMode.SAFE_STOP:
            raise Refused(ERR_RES_TEMP_NOT_ACCESSIBLE, "SAFE_STOP")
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
        if n > MAX_ENTRIES:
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
        if bit != 0xFF or ext != 0 or not 1 <= size <= MAX_DTO - 1:
            raise Refused(ERR_OUT_OF_RANGE)
        others = sum(s for j, (_, s) in enumerate(o.entries) if j != entry)
        if others + size > MAX_DTO - 1:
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
        if mode & 0x02 or mode & 0x10 or mode & 0x20:   # STIM, time stamps, PID off: not supported
            raise Refused(ERR_MODE_NOT_VALID)
        if event != 0 or prescaler < 1:
            raise Refused(ERR_OUT_OF_RANGE)
        dl.mode, dl.event, dl.prescaler, dl.priority = mode, event, prescaler, priority
        return bytes((RES,))

    def _get_daq_list_mode(self, d: bytes) -> bytes:
        dl = self._daq_list(d)
        mode = (0x40 if dl.running else 0) | (0x01 if dl.selected else 0) | (dl.mode & 0x0C)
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
        self._pids()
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
            for x in self.daq:
                if x.selected:
                    x.running, x.counter = mode == 1, 0
                    x.selected = False
        else:
            raise Refused(ERR_MODE_NOT_VALID)
        return bytes((RES,))

    def _daq_processor_info(self, d: bytes) -> bytes:
        # dynamic configuration, prescaler; absolute ODT numbers as PIDs
        return bytes((RES, 0x03)) + struct.pack("<HH", MAX_DAQ, 1) + bytes((0, 0x00))

    def _daq_resolution_info(self, d: bytes) -> bytes:
        return bytes((RES, 1, MAX_DTO - 1, 1, 0, 0, 0, 0))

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
                dtos.append(bytes((x.first_pid + j,)) + b"".join(self._read(a, s) for a, s in o.entries))
        return dtos


def ecu_slave(em) -> XcpSlave:
    """The slave of an EnergyManager: its image (the design it runs as strategy.active) bound to it.
    The runtime hands the binding its input supervisor at each run's start."""
    return XcpSlave(Layout(em.cal, em.design.name), EcuBinding(em))


_HANDLERS = {
    0xFF: XcpSlave._connect, 0xFE: XcpSlave._disconnect, 0xFD: XcpSlave._status, 0xFC: XcpSlave._synch,
    0xFB: XcpSlave._comm_mode_info, 0xFA: XcpSlave._get_id, 0xF6: XcpSlave._set_mta, 0xF5: XcpSlave._upload,
    0xF4: XcpSlave._short_upload, 0xF0: XcpSlave._download, 0xEB: XcpSlave._set_cal_page,
    0xEA: XcpSlave._get_cal_page, 0xE9: XcpSlave._pag_info, 0xE4: XcpSlave._copy_cal_page,
    0xE2: XcpSlave._set_daq_ptr, 0xE1: XcpSlave._write_daq, 0xE0: XcpSlave._set_daq_list_mode,
    0xDF: XcpSlave._get_daq_list_mode, 0xDE: XcpSlave._start_stop_daq_list, 0xDD: XcpSlave._start_stop_synch,
    0xDA: XcpSlave._daq_processor_info, 0xD9: XcpSlave._daq_resolution_info, 0xD7: XcpSlave._daq_event_info,
    0xD6: XcpSlave._free_daq, 0xD5: XcpSlave._alloc_daq, 0xD4: XcpSlave._alloc_odt, 0xD3: XcpSlave._alloc_odt_entry,
}
