"""A log's CAN frames in the formats other tools open, through python-can's writers.

``.asc`` and ``.blf`` (Vector CANalyzer/CANoe), ``.log`` (can-utils' candump/canplayer),
``.trc`` (PEAK PCAN-View), ``.csv`` (python-can's own) and ``.mf4`` (ASAM MDF 4 bus
logging: asammdf, ETAS INCA/MDA; needs the ``mf4`` extra). The frames are
``/can/raw``'s (``mcap_log.iter_frames``), in file order, at their log time (a
lock-step log's simulated time) or their receive time (``publish_time``).

The file is written under a temporary name beside OUT and renamed into place
once complete, so neither a failure nor an interruption leaves a partial file
under OUT's name or destroys a file already there.
"""

from __future__ import annotations

import os
import re
import secrets
import threading
import functools
from collections import Counter
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

import can
import numpy as np

from dbc.errors import EXIT_FAILED, OpenerError
from dbc.pycan import mf4_module
from vehicle_sim.bench.logs.mcap_log import RAW_TOPIC, ReadReport, iter_frames, read_metadata

MF4_INSTALL = "pip install 'opener-hil[mf4]'"
MAX_CHANNELS = 255   # distinct buses (header.frame_id) a numbered format gets: MDF's BusChannel is one byte
TIME_BASES = ("log", "receive")
_IFACE = re.compile(r"[A-Za-z][A-Za-z0-9_.-]{0,14}")   # a Linux interface name (IFNAMSIZ 16 with the NUL)


class ExportError(OpenerError):
    """An export that cannot be made or finished; the message is one line (exit 2 unless said)."""


class _AscWriter(can.ASCWriter):
    # python-can dates the file (its "date" line) at the time of the export; CANalyzer/CANoe
    # take the measurement's absolute time from it, so it is the first frame's time here.
    def __init__(self, file, start_s: float, **kwargs) -> None:
        self._start = datetime.fromtimestamp(start_s)
        super().__init__(file, **kwargs)

    def _format_header_datetime(self, dt: datetime) -> str:
        # python-can 4.6 writes the milliseconds unpadded (12:00:05.81 for 5.081 s), which every ASC
        # reader takes as 810 ms: the whole measurement then starts up to 0.9 s late. Three digits.
        return self._start.strftime(self.FORMAT_DATE.format(f"{self._start.microsecond // 1000:03d}"))


class _TrcWriter(can.TRCWriter):
    # the header names the file: OUT, not the temporary name it is written under
    def __init__(self, file, out: Path, **kwargs) -> None:
        super().__init__(file, **kwargs)
        self.filepath = os.path.abspath(out)


@functools.cache
def _mf4_writer() -> type:
    """python-can's MF4 writer, made where it is first needed: asammdf is loaded only then (dbc/pycan.py)."""
    mf4 = mf4_module()

    class _Mf4Writer(mf4.MF4Writer):
        """python-can's, with two changes.

        It starts the measurement at the time of the export and stores each frame's time
        relative to that: a log's frames would all lie before its start. Here the measurement
        starts at the first frame (UTC, as MDF's header time is).

        It appends each frame to the MDF on its own (asammdf's ``extend``, 1.6 ms a frame
        here: an hour's log would take longer to export than to record). Here its records
        are collected and appended in blocks."""

        BLOCK = 10_000   # frames a group appends at once (about 1 MB)

        def __init__(self, file, start_s: float, **kwargs) -> None:
            super().__init__(file, **kwargs)
            self._mdf.header.start_time = datetime.fromtimestamp(start_s, timezone.utc)
            # what a reader adds back: the header keeps microseconds
            self.last_timestamp = self._start_time = self._mdf.header.start_time.timestamp()
            self._pending: dict[int, list] = {}
            self._append = self._mdf.extend
            self._mdf.extend = self._collect  # the writer's one call of it, per frame

        def _collect(self, index: int, signals) -> None:
            # python-can hands over fresh one-record arrays each time: kept as they are
            (times, _), (record, _) = signals
            got = self._pending.setdefault(index, [])
            got.append((times, record))
            if len(got) >= self.BLOCK:
                self._flush(index)

        def _flush(self, index: int) -> None:
            got = self._pending.pop(index, [])
            if got:
                self._append(index, [(np.concatenate([t for t, _ in got]), None),
                                     (np.concatenate([r for _, r in got]), None)])

        def stop(self) -> None:
            for index in list(self._pending):
                self._flush(index)
            super().stop()

    return _Mf4Writer


@dataclass(frozen=True)
class Format:
    name: str
    opens_in: str
    make: Callable[[str, float, Path], can.io.generic.MessageWriter]   # (file, first frame's time, OUT)
    channels: str                 # "number": 1.. (the writer adds 1 to what it gets), "number1": as given,
    #                               "iface": an interface name, "": the format has no channel
    drops: frozenset = frozenset()   # kinds of frame the format cannot hold: "error", "remote", "fd"
    loses_fd_flag: bool = False


FORMATS: dict[str, Format] = {
    ".asc": Format("Vector ASC", "CANalyzer/CANoe", lambda p, t0, out: _AscWriter(p, t0), "number"),
    ".blf": Format("Vector BLF", "CANalyzer/CANoe", lambda p, t0, out: can.BLFWriter(p), "number"),
    ".log": Format("candump log", "can-utils (canplayer, log2asc)", lambda p, t0, out: can.CanutilsLogWriter(p), "iface"),
    # python-can's TRC writer has no error, remote or FD frames (it would skip them with a warning each)
    ".trc": Format("PEAK TRC 2.1", "PCAN-View", lambda p, t0, out: _TrcWriter(p, out), "number",
                   frozenset({"error", "remote", "fd"})),
    ".csv": Format("python-can CSV", "a spreadsheet, python-can", lambda p, t0, out: can.CSVWriter(p), "",
                   loses_fd_flag=True),
    ".mf4": Format("ASAM MDF 4 bus logging", "asammdf GUI, INCA, MDA", lambda p, t0, out: _mf4_writer()(p, t0), "number1"),
}


def supported() -> str:
    return ", ".join(FORMATS)


def check_format(out: Path) -> Format:
    """OUT's format by its suffix; ExportError for one that is unknown or whose library is missing."""
    fmt = FORMATS.get(out.suffix.lower())
    if fmt is None:
        said = f"unknown format '{out.suffix}'" if out.suffix else "no suffix to tell the format by"
        raise ExportError(f"{out}: {said} (supported: {supported()})")
    if out.suffix.lower() == ".mf4":
        try:
            _mf4_writer()
        except ImportError:
            raise ExportError(f"{out}: .mf4 needs asammdf: {MF4_INSTALL}") from None
    return fmt


def check_out(out: Path, log: Path) -> None:
    """OUT can be written: its folder exists, it is not a folder, not LOG itself."""
    parent = out.parent
    if not parent.exists():
        raise ExportError(f"{out}: folder {parent} does not exist")
    if not parent.is_dir():
        raise ExportError(f"{out}: {parent} is not a folder")
    if out.is_dir():
        raise ExportError(f"{out} is a folder")
    try:
        same = out.exists() and log.exists() and os.path.samefile(out, log)
    except OSError:
        same = False
    if same:
        raise ExportError(f"{out} is the log being exported")


def _printable(text: str, most: int = 60) -> str:
    """A name from the log for the one-line summary: no line breaks, no 1 MB string."""
    return "".join(c if c.isprintable() else "?" for c in text[:most])


def time_base(log: Path, base: str) -> str:
    """What the exported times are, for the summary."""
    if base == "receive":
        return "receive time (publish_time)"
    recorded = _printable(read_metadata(log).get("time", ""))
    if recorded.startswith("simulated"):
        return "log time = simulated (start + tick x 10 ms)"
    return f"log time = {recorded}" if recorded else "log time"


class _Channels:
    """Bus names (header.frame_id) to what the format writes: numbers 1.. in order of appearance,
    or interface names (a name that is none, such as a virtual bus's, becomes canN)."""

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self.seen: dict[str, object] = {}
        self._taken: set[str] = set()

    def get(self, name: str):
        got = self.seen.get(name)
        if got is not None or not self.kind:
            return got
        if len(self.seen) >= MAX_CHANNELS:
            raise ExportError(f"more than {MAX_CHANNELS} bus channels (header.frame_id) in the log")
        n = len(self.seen)   # 0-based
        if self.kind == "iface":
            got = name if _IFACE.fullmatch(name) and name not in self._taken else None
            while got is None or got in self._taken:
                got, n = f"can{n}", n + 1
            self._taken.add(got)
        else:
            got = n if self.kind == "number" else n + 1
        self.seen[name] = got
        return got

    def text(self) -> str:
        """'channel 1 = bus' for each, the first three."""
        def shown(v) -> str:
            return str(v + 1) if self.kind == "number" else str(v)
        pairs = [(name, v) for name, v in self.seen.items() if not (self.kind == "iface" and name == v)]
        parts = [f"{shown(v)} = {_printable(name) or '(unnamed)'}" for name, v in pairs[:3]]
        more = f", {len(pairs) - 3} more" if len(pairs) > 3 else ""
        return ("channel " + ", ".join(parts) + more) if parts else ""


def _bus_name(d: dict) -> str:
    header = d.get("header")
    name = header.get("frame_id") if isinstance(header, dict) else None
    return name if isinstance(name, str) else ""


@dataclass
class Export:
    """What an export wrote and met."""

    out: Path
    fmt: Format
    time_base: str
    frames: int = 0
    report: ReadReport = field(default_factory=ReadReport)
    dropped: Counter = field(default_factory=Counter)   # frames the format cannot hold, by kind
    fd_flag_lost: int = 0
    held_back: int = 0        # frames earlier than the one before (written at its time)
    channels: str = ""
    stopped: bool = False

    def summary(self) -> str:
        chan = f"; {self.channels}" if self.channels else ""
        return (f"exported {_count(self.frames, 'frame')} to {self.out} ({self.fmt.name}, for {self.fmt.opens_in}); "
                f"time base: {self.time_base}{chan}")

    def warnings(self, log: Path) -> list[str]:
        out = []
        if self.report.truncated:
            out.append(f"{log} is truncated {self.report.where}; exported what was readable")
        if self.report.rejected:
            out.append(f"{log}: {self.report.rejected_text()}")
        if self.dropped:
            kinds = ", ".join(sorted(f"{n} {_KINDS[k]}" for k, n in self.dropped.items()))
            out.append(f"{_count(sum(self.dropped.values()), 'frame')} not written ({kinds}): {self.fmt.name} "
                       "holds none")
        if self.fd_flag_lost:
            out.append(f"{_count(self.fd_flag_lost, 'CAN FD frame')} written with their data but without the FD flag "
                       f"({self.fmt.name} has none)")
        if self.held_back:
            out.append(f"{_count(self.held_back, 'frame')} earlier than the frame before written at its time "
                       "(the formats need rising times)")
        return out


_KINDS = {"error": "error", "remote": "remote", "fd": "CAN FD"}


def _count(n: int, what: str) -> str:
    return f"{n} {what}{'s' * (n != 1)}"


def _message(t_s: float, fid: int, data: bytes, d: dict, channel) -> tuple[can.Message, str | None]:
    """The frame as python-can's Message, and its kind where it is not a plain data frame."""
    # parse_frame checked id, data and dlc; the flags are truth values (a payload over 8 bytes is FD,
    # an id over 11 bits extended). A remote frame carries its DLC field (4 bits), no data.
    rtr, err = bool(d.get("is_rtr")), bool(d.get("is_error"))
    fd = bool(d.get("is_fd")) or len(data) > 8
    dlc = min(d.get("dlc") or 0, 15) if rtr else len(data)
    msg = can.Message(timestamp=t_s, arbitration_id=fid, data=b"" if rtr else data, dlc=dlc,
                      is_extended_id=bool(d.get("is_extended")) or fid > 0x7FF, is_error_frame=err,
                      is_remote_frame=rtr, is_fd=fd, channel=channel, check=False)
    return msg, "error" if err else "remote" if rtr else "fd" if fd else None


PROGRESS_FRAMES = 1000  # a lock-step log has ~1150 frames a simulated second


def export_log(log: Path, out: Path, base: str = "log", overwrite: bool = False,
               stop: threading.Event | None = None, on_progress=None) -> Export:
    """Write LOG's frames to OUT in the format of its suffix. ExportError: OUT unusable, no frame to
    export, or the writing failed (then nothing is left at OUT: a file there before is untouched).
    ``stop`` set: the export ends without a file (``Export.stopped``). LogError: LOG is no MCAP log.
    ``on_progress(t_s)``: the log's seconds exported, every PROGRESS_FRAMES frames."""
    fmt = check_format(out)
    check_out(out, log)
    if base not in TIME_BASES:
        raise ExportError(f"time base {base!r:.40}: use one of {', '.join(TIME_BASES)}")
    res = Export(out, fmt, time_base(log, base))
    chans = _Channels(fmt.channels)
    writer = None
    tmp: str | None = None
    try:
        last = first = None
        for i, (t_ns, fid, data, d) in enumerate(iter_frames(log, res.report, publish_time=base == "receive")):
            if stop is not None and stop.is_set():
                res.stopped = True
                break
            t = t_ns / 1e9
            if on_progress is not None and i % PROGRESS_FRAMES == 0:
                first = t if first is None else first
                on_progress(t - first)
            if last is not None and t < last:
                res.held_back += 1
                t = last
            last = t
            msg, kind = _message(t, fid, data, d, chans.get(_bus_name(d)))
            if kind in fmt.drops:
                res.dropped[kind] += 1
                continue
            if writer is None:
                # made at the first frame: the writers date the file from it, and a log without
                # frames leaves nothing behind
                tmp = _temp_beside(out)
                writer = _open(fmt, tmp, t, out)
            if fmt.loses_fd_flag and msg.is_fd:
                res.fd_flag_lost += 1
            try:
                writer.on_message_received(msg)
            except OSError as exc:
                raise ExportError(f"cannot write {out}: {exc.strerror or exc}", EXIT_FAILED) from None
            res.frames += 1
        if res.stopped:
            return res
        if writer is None:
            raise ExportError(_nothing(log, res))
        try:
            w, writer = writer, None
            w.stop()
        except OSError as exc:
            raise ExportError(f"cannot write {out}: {exc.strerror or exc}", EXIT_FAILED) from None
        _move(tmp, out, overwrite)
        tmp = None
        res.channels = chans.text()
        return res
    finally:
        if writer is not None:
            try:
                writer.stop()
            except Exception:  # noqa: BLE001 - the file is discarded; the error that got here is the one to tell
                pass
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:
                pass


def _nothing(log: Path, res: Export) -> str:
    why = [res.report.rejected_text()] if res.report.rejected else []
    if res.dropped:
        why.append(f"{_count(sum(res.dropped.values()), 'frame')} {res.fmt.name} cannot hold")
    if res.report.truncated:
        why.append(f"the log is truncated {res.report.where}")
    return f"{log}: no CAN frames on {RAW_TOPIC} to export" + (f" ({'; '.join(why)})" if why else "")


def _temp_beside(out: Path) -> str:
    """A new hidden file beside OUT (in its folder, so the rename is atomic), with the
    permissions a new file gets there (umask), not mkstemp's 0600."""
    for _ in range(100):
        tmp = out.parent / f".{out.name}.{secrets.token_hex(4)}.part"
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
            return str(tmp)
        except FileExistsError:
            continue
        except OSError as exc:
            raise ExportError(f"cannot write in {out.parent}: {exc.strerror or exc}") from None
    raise ExportError(f"cannot write in {out.parent}: no free temporary name")


def _open(fmt: Format, tmp: str, t0: float, out: Path):
    try:
        return fmt.make(tmp, t0, out)
    except OSError as exc:
        raise ExportError(f"cannot write {out}: {exc.strerror or exc}") from None


def _move(tmp: str, out: Path, overwrite: bool) -> None:
    """The finished file to OUT: replacing a file only with ``overwrite``, also one that appeared
    while the export ran (a hard link fails on an existing name; rename would replace it)."""
    try:
        if overwrite:
            os.replace(tmp, out)
            return
        try:
            os.link(tmp, out)
        except FileExistsError:
            raise ExportError(f"{out} exists: refusing to overwrite it (choose another file, or add --overwrite)") \
                from None
        except OSError:   # a file system without hard links: the check and the rename are two steps
            if out.exists():
                raise ExportError(f"{out} exists: refusing to overwrite it (choose another file, or add --overwrite)") \
                    from None
            os.replace(tmp, out)
            return
        os.unlink(tmp)
    except ExportError:
        raise
    except OSError as exc:
        raise ExportError(f"cannot write {out}: {exc.strerror or exc}", EXIT_FAILED) from None
