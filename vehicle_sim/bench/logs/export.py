"""A log's CAN frames in the formats other tools open, through python-can's writers (``writers``
holds the three whose start time or speed needed a change).

``.asc`` and ``.blf`` (Vector CANalyzer/CANoe), ``.log`` (can-utils' candump/canplayer),
``.trc`` (PEAK PCAN-View), ``.csv`` (python-can's own) and ``.mf4`` (ASAM MDF 4 bus
logging: asammdf, ETAS INCA/MDA; needs the ``mf4`` extra). The frames are
``/can/raw``'s (``mcap_reader.iter_frames``), in file order, at their log time (a
lock-step log's simulated time) or their receive time (``publish_time``).

Where the file is written until it is complete (``_stage``): a crash - SIGKILL, the
OOM killer, a power cut - must leave neither a partial file under OUT's name nor a
temporary one beside it, and a file already at OUT stays untouched unless replaced.
On Linux the file is an unnamed one in OUT's folder (``O_TMPFILE``): it has no name
until it is linked to OUT once complete, so a process killed at any point before
leaves nothing to clean up, and the link fails on an existing name (no overwrite
without ``--overwrite``, even for a file that appeared while the export ran). The
writers get ``/proc/self/fd/N`` as their file name: they open it as they would any
path (the ASC/CSV/TRC/log writers in text mode, BLF seeking back to its header,
asammdf saving into the open file), so every format's bytes are what they were when
the writers wrote to a named file. With ``--overwrite`` the complete file is linked
to a hidden name and renamed over OUT: a named file exists for those microseconds only.
Where there is no ``O_TMPFILE`` (another OS, or a file system without it: NFS, some
FUSE ones) or no /proc, the file is written under a hidden name,
``.OUT.PID@HOST.XXXXXXXX.part``, renamed into place once complete; a crash leaves that
file, and the next export of the same OUT removes the ones whose process, on this
host, is gone (a pid in use again keeps its file for a later export to remove; a
file of a live export, or of another host sharing the folder, is never touched).

Every name shown (OUT, LOG, their folders, in errors too) goes through ``shown``: a
name with a line break or a terminal escape in it can neither forge a line of the
command's output nor drive the terminal.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import secrets
import shlex
import socket
import threading
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import can

from dbc.common.errors import EXIT_FAILED, OpenerError
from vehicle_sim.bench.logs.mcap_reader import LogError, ReadReport, iter_frames, read_metadata
from vehicle_sim.bench.logs.mcap_schema import RAW_TOPIC
from vehicle_sim.bench.logs.writers import AscWriter, TrcWriter, mf4_writer

MF4_INSTALL = "pip install 'opener-hil[mf4]'"
MAX_CHANNELS = 255   # distinct buses (header.frame_id) a numbered format gets: MDF's BusChannel is one byte
TIME_BASES = ("log", "receive")
_IFACE = re.compile(r"[A-Za-z][A-Za-z0-9_.-]{0,14}")   # a Linux interface name (IFNAMSIZ 16 with the NUL)


class ExportError(OpenerError):
    """An export that cannot be made or finished; the message is one line (exit 2 unless said)."""


# -- names as they are shown ---------------------------------------------------------------
_NAMED_ESCAPES = {"\\": "\\\\", "'": "\\'", "\n": "\\n", "\r": "\\r", "\t": "\\t", "\x1b": "\\e"}


def _escaped(c: str) -> str:
    got = _NAMED_ESCAPES.get(c)
    if got is not None:
        return got
    n = ord(c)
    if 0xDC80 <= n <= 0xDCFF:   # a byte of a name that is no UTF-8 (os.fsdecode's surrogateescape)
        return f"\\x{n - 0xDC00:02x}"
    if c.isprintable():
        return c
    if n < 0x80:
        return f"\\x{n:02x}"
    return f"\\u{n:04x}" if n <= 0xFFFF else f"\\U{n:08x}"


def shown(name: str | os.PathLike, quote_safe: bool = False) -> str:
    """A file name as the shell would take it back: as it is where that is safe, else
    quoted; one with a character that is not printable (a line break, an ANSI escape, a
    byte that is no UTF-8) as bash's ``$'...'`` with escapes. So a name can neither forge a
    line of output nor reach the terminal as a control sequence, and what is shown can be
    pasted into a shell to name the same file. ``quote_safe``: quoted even where it is safe
    (a name inside a sentence)."""
    text = os.fspath(name)
    if isinstance(text, bytes):
        text = os.fsdecode(text)
    if text.isprintable():
        quoted = shlex.quote(text)
        return f"'{quoted}'" if quote_safe and quoted == text else quoted
    return "$'" + "".join(_escaped(c) for c in text) + "'"


def one_line(text: str) -> str:
    """TEXT with every character that is not printable escaped: the last guard of a line of
    output whose parts come from elsewhere (another module's message, a log's contents)."""
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else _escaped(c) for c in text)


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
    ".asc": Format("Vector ASC", "CANalyzer/CANoe", lambda p, t0, out: AscWriter(p, t0), "number"),
    ".blf": Format("Vector BLF", "CANalyzer/CANoe", lambda p, t0, out: can.BLFWriter(p), "number"),
    ".log": Format("candump log", "can-utils (canplayer, log2asc)", lambda p, t0, out: can.CanutilsLogWriter(p), "iface"),
    # python-can's TRC writer has no error, remote or FD frames (it would skip them with a warning each)
    ".trc": Format("PEAK TRC 2.1", "PCAN-View", lambda p, t0, out: TrcWriter(p, out), "number",
                   frozenset({"error", "remote", "fd"})),
    ".csv": Format("python-can CSV", "a spreadsheet, python-can", lambda p, t0, out: can.CSVWriter(p), "",
                   loses_fd_flag=True),
    ".mf4": Format("ASAM MDF 4 bus logging", "asammdf GUI, INCA, MDA", lambda p, t0, out: mf4_writer()(p, t0), "number1"),
}


def supported() -> str:
    return ", ".join(FORMATS)


def check_format(out: Path) -> Format:
    """OUT's format by its suffix; ExportError for one that is unknown or whose library is missing."""
    fmt = FORMATS.get(out.suffix.lower())
    if fmt is None:
        said = f"unknown format {shown(out.suffix, quote_safe=True)}" if out.suffix else "no suffix to tell the format by"
        raise ExportError(f"{shown(out)}: {said} (supported: {supported()})")
    if out.suffix.lower() == ".mf4":
        try:
            mf4_writer()
        except ImportError:
            raise ExportError(f"{shown(out)}: .mf4 needs asammdf: {MF4_INSTALL}") from None
    return fmt


def check_out(out: Path, log: Path) -> None:
    """OUT can be written: its folder exists, it is not a folder, not LOG itself."""
    parent = out.parent
    if not parent.exists():
        raise ExportError(f"{shown(out)}: folder {shown(parent)} does not exist")
    if not parent.is_dir():
        raise ExportError(f"{shown(out)}: {shown(parent)} is not a folder")
    if out.is_dir():
        raise ExportError(f"{shown(out)} is a folder")
    try:
        same = out.exists() and log.exists() and os.path.samefile(out, log)
    except OSError:
        same = False
    if same:
        raise ExportError(f"{shown(out)} is the log being exported")


def refuse_existing(out: Path, overwrite: bool) -> None:
    """An existing OUT needs --overwrite: said before the log is read (the final link says
    it too, for a file that appears while the export runs). A device or a FIFO is no file
    to lose, as for a run's --log."""
    if not overwrite and out.is_file():
        raise ExportError(f"{shown(out)} exists: refusing to overwrite a log (choose another file, or add --overwrite)")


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
        return (f"exported {_count(self.frames, 'frame')} to {shown(self.out)} ({self.fmt.name}, for {self.fmt.opens_in}); "
                f"time base: {self.time_base}{chan}")

    def warnings(self, log: Path) -> list[str]:
        out = []
        if self.report.truncated:
            out.append(f"{shown(log)} is truncated {self.report.where}; exported what was readable")
        if self.report.rejected:
            out.append(f"{shown(log)}: {self.report.rejected_text()}")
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
               stop: threading.Event | None = None,
               on_progress: Callable[[float], object] | None = None) -> Export:
    """Write LOG's frames to OUT in the format of its suffix. ExportError: OUT unusable, no frame to
    export, or the writing failed (then nothing is left at OUT: a file there before is untouched).
    ``stop`` set: the export ends without a file (``Export.stopped``). LogError: LOG is no MCAP log.
    ``on_progress(t_s)``: the log's seconds exported, every PROGRESS_FRAMES frames."""
    fmt = check_format(out)
    check_out(out, log)
    if base not in TIME_BASES:
        raise ExportError(f"time base {base!r:.40}: use one of {', '.join(TIME_BASES)}")
    _sweep(out)
    with _shown_log_errors(log):
        return _export(log, out, fmt, base, overwrite, stop, on_progress)


def _export(log: Path, out: Path, fmt: Format, base: str, overwrite: bool, stop: threading.Event | None,
            on_progress: Callable[[float], object] | None) -> Export:
    res = Export(out, fmt, time_base(log, base))
    chans = _Channels(fmt.channels)
    writer = None
    staged: _Staged | None = None
    try:
        last = first = None
        last_header: object = ()
        channel = None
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
            header = d.get("header")
            if header is not last_header:   # (format 2: the frames of a message share theirs)
                last_header, channel = header, chans.get(_bus_name(d))
            msg, kind = _message(t, fid, data, d, channel)
            if kind in fmt.drops:
                res.dropped[kind] += 1
                continue
            if writer is None:
                # made at the first frame: the writers date the file from it, and a log without
                # frames leaves nothing behind
                staged = _stage(out)
                writer = _open(fmt, staged.path, t, out)
            if fmt.loses_fd_flag and msg.is_fd:
                res.fd_flag_lost += 1
            try:
                writer.on_message_received(msg)
            except OSError as exc:
                raise ExportError(f"cannot write {shown(out)}: {exc.strerror or exc}", EXIT_FAILED) from None
            res.frames += 1
        if res.stopped:
            return res
        if writer is None or staged is None:
            raise ExportError(_nothing(log, res))
        try:
            w, writer = writer, None
            w.stop()
        except OSError as exc:
            raise ExportError(f"cannot write {shown(out)}: {exc.strerror or exc}", EXIT_FAILED) from None
        staged.publish(out, overwrite)
        res.channels = chans.text()
        return res
    finally:
        if writer is not None:
            try:
                writer.stop()
            except Exception:  # noqa: BLE001 - the file is discarded; the error that got here is the one to tell
                pass
        if staged is not None:
            staged.close()


@contextlib.contextmanager
def _shown_log_errors(log: Path) -> Iterator[None]:
    """mcap_reader's errors start with the log's name as it is: here as ``shown`` shows it."""
    try:
        yield
    except LogError as exc:
        msg, raw = str(exc), f"{log}:"
        if msg.startswith(raw):
            msg = f"{shown(log)}:{msg[len(raw):]}"
        raise LogError(one_line(msg), exc.code) from None


def _nothing(log: Path, res: Export) -> str:
    why = [res.report.rejected_text()] if res.report.rejected else []
    if res.dropped:
        why.append(f"{_count(sum(res.dropped.values()), 'frame')} {res.fmt.name} cannot hold")
    if res.report.truncated:
        why.append(f"the log is truncated {res.report.where}")
    return f"{shown(log)}: no CAN frames on {RAW_TOPIC} to export" + (f" ({'; '.join(why)})" if why else "")


def _open(fmt: Format, path: str, t0: float, out: Path) -> can.io.generic.MessageWriter:
    try:
        return fmt.make(path, t0, out)
    except OSError as exc:
        raise ExportError(f"cannot write {shown(out)}: {exc.strerror or exc}") from None


def _exists(out: Path) -> ExportError:
    return ExportError(f"{shown(out)} exists: refusing to overwrite it (choose another file, or add --overwrite)")


# -- where the file is written until it is complete (the module's docstring says why) ----------
class _Staged(Protocol):
    path: str   # what the writer opens

    def publish(self, out: Path, overwrite: bool) -> None:
        """The complete file to OUT; ExportError if it cannot be (OUT exists without ``overwrite``)."""

    def close(self) -> None:
        """Done with it: a file not published is gone."""


_HOST = re.sub(r"[^A-Za-z0-9-]", "", socket.gethostname().split(".")[0])[:32] or "host"


def _part_name(out: Path) -> str:
    return f".{out.name}.{os.getpid()}@{_HOST}.{secrets.token_hex(4)}.part"


def _alive(pid: int) -> bool:
    """Whether PID may still be exporting; True where that cannot be told (a file is removed
    only when its process is known to be gone)."""
    if pid == os.getpid() or os.name != "posix":   # Windows' os.kill(pid, 0) would kill it
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):   # another user's process; a pid no kernel gives
        return True
    return True


def _sweep(out: Path) -> None:
    """Remove the hidden files earlier exports of OUT on this host left when they were killed."""
    stale = re.compile(re.escape(f".{out.name}.") + r"(\d{1,10})@" + re.escape(_HOST) + r"\.[0-9a-f]{8}\.part")
    try:
        names = os.listdir(out.parent)
    except OSError:
        return   # the export's own open of the folder says why
    for name in names:
        m = stale.fullmatch(name)
        if m is not None and not _alive(int(m.group(1))):
            with contextlib.suppress(OSError):   # another export of OUT removed it first
                os.unlink(out.parent / name)


def _stage(out: Path) -> _Staged:
    return _Unnamed.make(out.parent) or _Named.make(out)


class _Unnamed:
    """An O_TMPFILE file in OUT's folder: it has a name only once complete."""

    def __init__(self, dir_fd: int, fd: int) -> None:
        self._dir_fd, self._fd = dir_fd, fd
        self.path = f"/proc/self/fd/{fd}"

    @classmethod
    def make(cls, folder: Path) -> _Unnamed | None:
        """None where the system or the folder's file system has no unnamed files."""
        flag = getattr(os, "O_TMPFILE", 0)
        if not flag or not os.path.isdir("/proc/self/fd"):
            return None
        try:
            dir_fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
        except OSError as exc:
            raise ExportError(f"cannot write in {shown(folder)}: {exc.strerror or exc}") from None
        try:
            # 0o666: the permissions a new file gets there (umask), as the writers' own open would give
            fd = os.open(".", flag | os.O_WRONLY, 0o666, dir_fd=dir_fd)
        except OSError as exc:
            os.close(dir_fd)
            # EOPNOTSUPP: a file system without it; EISDIR/EINVAL: a kernel older than 3.11
            if exc.errno in (errno.EOPNOTSUPP, errno.EISDIR, errno.EINVAL):
                return None
            raise ExportError(f"cannot write in {shown(folder)}: {exc.strerror or exc}") from None
        return cls(dir_fd, fd)

    def _link(self, name: str) -> None:
        # a dst_dir_fd makes Python use linkat(AT_SYMLINK_FOLLOW), which links the file the /proc
        # link stands for; without it, link(2) would link the /proc link itself (EXDEV)
        os.link(self.path, name, dst_dir_fd=self._dir_fd)

    def publish(self, out: Path, overwrite: bool) -> None:
        try:
            if not overwrite:
                try:
                    self._link(out.name)   # fails on an existing name, also one made while the export ran
                except FileExistsError:
                    raise _exists(out) from None
                return
            # link(2) replaces nothing: the file gets a hidden name first, then is renamed over OUT
            for _ in range(100):
                part = _part_name(out)
                try:
                    self._link(part)
                    break
                except FileExistsError:
                    continue
            else:
                raise ExportError(f"cannot write in {shown(out.parent)}: no free temporary name", EXIT_FAILED)
            try:
                os.replace(part, out.name, src_dir_fd=self._dir_fd, dst_dir_fd=self._dir_fd)
            except OSError:
                with contextlib.suppress(OSError):
                    os.unlink(part, dir_fd=self._dir_fd)
                raise
        except ExportError:
            raise
        except OSError as exc:
            raise ExportError(f"cannot write {shown(out)}: {exc.strerror or exc}", EXIT_FAILED) from None

    def close(self) -> None:
        for fd in (self._fd, self._dir_fd):
            with contextlib.suppress(OSError):
                os.close(fd)


class _Named:
    """A hidden file beside OUT, renamed into place once complete (where there is no O_TMPFILE)."""

    def __init__(self, path: str) -> None:
        self.path = path
        self._left: bool = True

    @classmethod
    def make(cls, out: Path) -> _Named:
        for _ in range(100):
            path = out.parent / _part_name(out)
            try:
                # 0o666, not mkstemp's 0600: the permissions a new file gets there (umask)
                os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
                return cls(str(path))
            except FileExistsError:
                continue
            except OSError as exc:
                raise ExportError(f"cannot write in {shown(out.parent)}: {exc.strerror or exc}") from None
        raise ExportError(f"cannot write in {shown(out.parent)}: no free temporary name")

    def publish(self, out: Path, overwrite: bool) -> None:
        """Replacing a file only with ``overwrite``, also one that appeared while the export ran
        (a hard link fails on an existing name; rename would replace it)."""
        try:
            if overwrite:
                os.replace(self.path, out)
                self._left = False
                return
            try:
                os.link(self.path, out)
            except FileExistsError:
                raise _exists(out) from None
            except OSError:   # a file system without hard links: the check and the rename are two steps
                if out.exists():
                    raise _exists(out) from None
                os.replace(self.path, out)
                self._left = False
                return
            # OUT is complete; close() removes the hidden name
        except ExportError:
            raise
        except OSError as exc:
            raise ExportError(f"cannot write {shown(out)}: {exc.strerror or exc}", EXIT_FAILED) from None

    def close(self) -> None:
        if self._left:
            with contextlib.suppress(OSError):
                os.unlink(self.path)
