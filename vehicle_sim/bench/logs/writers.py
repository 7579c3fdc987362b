"""python-can's writers, with what an export of a log needs changed.

python-can's ASC, TRC and MF4 writers date the measurement at the time they
are made, which for an export is not the measurement's time; the MF4 writer
also appends frame by frame (asammdf's ``extend`` a frame), which is what
made .mf4 the slowest format. Each class here is python-can's, with exactly
those changes, each said in the class; the bytes are otherwise python-can's.
The other formats (.blf, .log, .csv) use python-can's writers as they are.
"""

from __future__ import annotations

import functools
import os
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import can
import numpy as np

from dbc.common.pycan import mf4_module


class AscWriter(can.ASCWriter):
    # python-can dates the file (its "date" line) at the time of the export; CANalyzer/CANoe
    # take the measurement's absolute time from it, so it is the first frame's time here.
    def __init__(self, file, start_s: float, **kwargs) -> None:
        self._start = datetime.fromtimestamp(start_s)
        super().__init__(file, **kwargs)

    def _format_header_datetime(self, dt: datetime) -> str:
        # python-can 4.6 writes the milliseconds unpadded (12:00:05.81 for 5.081 s), which every ASC
        # reader takes as 810 ms: the whole measurement then starts up to 0.9 s late. Three digits.
        return self._start.strftime(self.FORMAT_DATE.format(f"{self._start.microsecond // 1000:03d}"))


class TrcWriter(can.TRCWriter):
    # the header names the file: OUT, not the temporary name it is written under
    def __init__(self, file, out: Path, **kwargs) -> None:
        super().__init__(file, **kwargs)
        self.filepath = os.path.abspath(out)


@functools.cache
def mf4_writer() -> type:
    """python-can's MF4 writer, made where it is first needed: asammdf is loaded only then (dbc/common/pycan.py)."""
    mf4 = mf4_module()
    base: Any = mf4.MF4Writer   # a class of a module loaded here, at run time: none mypy can name

    class _Mf4Writer(base):
        """python-can's, with two changes.

        It starts the measurement at the time of the export and stores each frame's time
        relative to that: a log's frames would all lie before its start. Here the measurement
        starts at the first frame (UTC, as MDF's header time is).

        It fills a one-record numpy array per frame (a dozen field assignments) and appends it to
        the MDF on its own (asammdf's ``extend``, 1.6 ms a frame here). Here a frame is a row of
        Python values, and each BLOCK of them becomes the same records column by column and is
        appended at once: the same groups, channels and values as python-can's (a test reads both
        back with asammdf)."""

        BLOCK = 100_000   # frames a group appends at once (about 8 MB of records)

        def __init__(self, file, start_s: float, **kwargs) -> None:
            super().__init__(file, **kwargs)
            self._mdf.header.start_time = datetime.fromtimestamp(start_s, UTC)
            # what a reader adds back: the header keeps microseconds
            self.last_timestamp = self._start_time = self._mdf.header.start_time.timestamp()
            self._rows: list[list] = [[], [], []]   # data, error, remote frames
            self._channels: dict = {}

        def on_message_received(self, msg: can.Message) -> None:
            # python-can's on_message_received, field for field
            ch = msg.channel
            try:
                channel = self._channels[ch]
            except KeyError:
                channel = self._channels[ch] = mf4.channel2int(ch)
            t = msg.timestamp
            if t is None:
                t = self.last_timestamp
            elif t > self.last_timestamp:
                self.last_timestamp = t
            t -= self._start_time
            group = 2 if msg.is_remote_frame else 1 if msg.is_error_frame else 0
            row: tuple[Any, ...]   # a remote frame's is shorter
            if group == 2:
                row = (t, channel, msg.arbitration_id, int(msg.is_extended_id), 0 if msg.is_rx else 1, msg.dlc)
            elif msg.is_fd:
                row = (t, channel, msg.arbitration_id, int(msg.is_extended_id), 0 if msg.is_rx else 1,
                       mf4.len2dlc(msg.dlc), bytes(msg.data), int(msg.error_state_indicator), int(msg.bitrate_switch), 1)
            else:
                row = (t, channel, msg.arbitration_id, int(msg.is_extended_id), 0 if msg.is_rx else 1, msg.dlc,
                       bytes(msg.data), 0, 0, 0)
            rows = self._rows[group]
            rows.append(row)
            if len(rows) >= self.BLOCK:
                self._flush(group)

        def _flush(self, group: int) -> None:
            rows = self._rows[group]
            if not rows:
                return
            self._rows[group] = []
            prefix, dtype = (("CAN_DataFrame", mf4.STD_DTYPE), ("CAN_ErrorFrame", mf4.ERR_DTYPE),
                             ("CAN_RemoteFrame", mf4.RTR_DTYPE))[group]
            n = len(rows)
            rec = np.zeros(n, dtype=dtype)
            cols = list(zip(*rows))
            rec[f"{prefix}.BusChannel"] = [0 if c is None else c for c in cols[1]]
            rec[f"{prefix}.ID"] = cols[2]
            rec[f"{prefix}.IDE"] = cols[3]
            rec[f"{prefix}.Dir"] = cols[4]
            rec[f"{prefix}.DLC"] = cols[5]
            if group != 2:
                rec[f"{prefix}.DataLength"] = [len(d) for d in cols[6]]
                rec[f"{prefix}.DataBytes"] = np.frombuffer(b"".join(d.ljust(64, b"\0") for d in cols[6]),
                                                          dtype=np.uint8).reshape(n, 64)
                rec[f"{prefix}.ESI"] = cols[7]
                rec[f"{prefix}.BRS"] = cols[8]
                rec[f"{prefix}.EDL"] = cols[9]
            self._mdf.extend(group, [(np.array(cols[0], dtype="<f8"), None), (rec, None)])

        def stop(self) -> None:
            for group in range(3):
                self._flush(group)
            super().stop()

    return _Mf4Writer
