"""The slave's DAQ lists: dynamic configuration (FREE/ALLOC_DAQ, ALLOC_ODT(_ENTRY), SET_DAQ_PTR,
WRITE_DAQ), modes and START/STOP, the budget a configuration must keep (frames a step and share
of the bus, checked at START), the info commands, and the 10 ms event that samples them.

A mixin of ``XcpSlave`` (firmware_py.xcp.slave), which owns the session, the memory and the pages
these methods read through ``_read``; the attributes declared here are set in its ``__init__``.
"""

from __future__ import annotations

import struct
from typing import Any

from firmware_py.xcp.protocol import (
    DAQ_MAX_FRAMES_PER_STEP,
    DTO_BITS,
    ERR_DAQ_ACTIVE,
    ERR_DAQ_CONFIG,
    ERR_MEMORY_OVERFLOW,
    ERR_MODE_NOT_VALID,
    ERR_OUT_OF_RANGE,
    ERR_SEQUENCE,
    EVENT_NAME,
    EVENT_NAME_ADDR,
    MAX_DAQ,
    MAX_ODT_TOTAL,
    RES,
    STEP_S,
    TS_TICKS,
    TS_UNIT_1MS,
    DaqList,
    Odt,
    Refused,
    dto_frame_length,
    fd_frame_bits,
)


class DaqLists:
    daq: list[DaqList]
    _alloc: int
    _ptr: tuple[int, int, int] | None
    mta: int
    fd: bool
    bitrate: int
    data_bitrate: int
    max_dto: int
    max_entries: int
    ts_bytes: int
    daq_max_share: float
    ecu_mode: int
    _last: tuple[Any, ...] | None

    def _read(self, addr: int, n: int) -> bytes:  # XcpSlave's: the memory image
        raise NotImplementedError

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
