"""The slave's calibration memory: two pages of segment 0 (0 the working page the masters write,
1 the reference page, the calibration files as loaded), DOWNLOAD's staging of partial elements and
its checks (the A2L's limits, the constraints between values: the safety envelope), the page
commands, and the change records a step takes up (``apply_pending``) and replay injects.

A mixin of ``XcpSlave`` (firmware_py.xcp.slave), which owns the session and sets the attributes
declared here in its ``__init__``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from firmware_py.core.signals import EcuMode
from firmware_py.xcp.image import CAL_BASE, EPK_ADDR, MEAS_BASE, TYPES, EcuBinding, Item, Layout, check_active
from firmware_py.xcp.protocol import (
    ERR_ACCESS_DENIED,
    ERR_MODE_NOT_VALID,
    ERR_OUT_OF_RANGE,
    ERR_PAGE_NOT_VALID,
    ERR_RES_TEMP_NOT_ACCESSIBLE,
    ERR_SEGMENT_NOT_VALID,
    ERR_WRITE_PROTECTED,
    PAGE_REFERENCE,
    PAGE_WORKING,
    RES,
    Refused,
)


class CalPages:
    layout: Layout
    binding: EcuBinding | None
    reference: bytes
    working: bytearray
    stage: bytearray
    dirty: bytearray
    meas: bytearray
    ids: bytearray
    ecu_page: int
    xcp_page: int
    ecu_mode: int
    _pending_items: dict[str, Item]
    _pending_writes: list[dict[str, Any]]

    # -- pages -------------------------------------------------------------------------
    def _page(self, page: int):
        return self.working if page == PAGE_WORKING else self.reference

    @property
    def effective(self):
        """The page the ECU runs on."""
        return self._page(self.ecu_page)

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

