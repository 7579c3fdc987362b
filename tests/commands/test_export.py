"""``opener export LOG OUT``: a log's frames in the formats of CANalyzer/CANoe, can-utils,
PCAN-View, python-can and asammdf/INCA, read back with python-can (and asammdf itself for
``.mf4``), real files and tools throughout; the round trip through python-can's
``logconvert`` into a log that ``opener replay`` finds identical; the refusals.
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest
from mcap.writer import CompressionType, Writer

from dbc.common.pycan import mf4_module
from vehicle_sim.bench.logs.mcap_reader import ReadReport, iter_frames

TICK = 0.01
SUFFIXES = (".asc", ".blf", ".log", ".trc", ".csv", ".mf4")

# What each format keeps of a frame's time (s), as read back by python-can: the first frame's
# (absolute) time, and the times after it (relative to the first). Float seconds near 1.8e9
# themselves resolve 0.24 us.
RESOLUTION = {
    # the measurement's start ("Begin Triggerblock", local time) to the millisecond, the frames'
    # times after it with 6 decimals
    ".asc": (1e-3, 1.5e-6),
    # the header's SYSTEMTIME to the millisecond, each object's time after it in ns
    ".blf": (1.5e-6, 1.5e-6),
    # absolute times with 6 decimals
    ".log": (1.5e-6, 1.5e-6),
    # $STARTTIME in days as a float (~1 us), offsets in ms with 3 decimals
    ".trc": (2.5e-6, 2.5e-6),
    # the float itself (repr)
    ".csv": (1e-6, 1e-6),
    # the MDF header's start (microseconds in Python's datetime), times after it as float64
    ".mf4": (1.5e-6, 1.5e-6),
}


def _reader(path: Path):
    if path.suffix == ".mf4":  # python-can's MF4 reader, with asammdf loaded (the rig imports python-can without it)
        return mf4_module().MF4Reader(path)
    # python-can's ASC reader gives times relative to the measurement's start unless told otherwise
    return can.LogReader(path, relative_timestamp=False) if path.suffix == ".asc" else can.LogReader(path)


def _read_back(path: Path) -> list[can.Message]:
    with _reader(path) as r:
        return list(r)


def _leftovers(folder: Path) -> list[str]:
    return [p.name for p in folder.iterdir() if p.name.endswith(".part")]


def _writing(proc: subprocess.Popen, folder: Path) -> int:
    """The bytes an export process has written so far into its file in FOLDER: an unnamed
    one (O_TMPFILE, seen in /proc as ``FOLDER/#inode (deleted)``) or a hidden ``.part``."""
    most = 0
    try:
        fds = os.listdir(f"/proc/{proc.pid}/fd")
    except OSError:
        fds = []
    for fd in fds:
        try:
            if os.readlink(f"/proc/{proc.pid}/fd/{fd}").startswith(f"{folder}/#"):
                most = max(most, os.stat(f"/proc/{proc.pid}/fd/{fd}").st_size)
        except OSError:   # closed meanwhile
            continue
    for name in _leftovers(folder):
        with contextlib.suppress(OSError):
            most = max(most, (folder / name).stat().st_size)
    return most


def _catch_writing(proc: subprocess.Popen, folder: Path, at_least: int = 100_000) -> int:
    """Wait until the export has written AT_LEAST bytes (it writes for a second or more)."""
    deadline = time.monotonic() + 60
    while (got := _writing(proc, folder)) < at_least and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.001)
    # if it ended before, say how
    assert got >= at_least, ("the export was never caught writing", got, proc.poll(),
                             proc.stderr.read() if proc.poll() is not None and proc.stderr else "")
    return got


@pytest.fixture(scope="module")
def run_log(tmp_path_factory, opener):
    """A fresh lock-step log of 10 s (simulated time) and its frames as iter_frames reads them."""
    d = tmp_path_factory.mktemp("export")
    log = d / "run.mcap"
    p = opener("run", "--no-reference", "--cycle", "NEDC", "--duration", "10", "--embedded", "--log", log, timeout=240)
    assert p.returncode == 0, p.stderr
    rep = ReadReport()
    frames = list(iter_frames(log, rep))
    assert frames and not rep.truncated and not rep.rejected
    receive = [t for t, *_ in iter_frames(log, publish_time=True)]
    t0 = frames[0][0]
    # the premise of the time checks: simulated time, whole ticks of 10 ms
    assert all((t - t0) % 10_000_000 == 0 for t, *_ in frames)
    return log, frames, receive


def _check_frames(got_ids, got_data, got_times, frames, suffix):
    assert len(got_ids) == len(frames)
    assert got_ids == [fid for _, fid, _, _ in frames]
    assert got_data == [data for _, _, data, _ in frames]
    first_tol, tol = RESOLUTION[suffix]
    t0 = frames[0][0] / 1e9
    assert abs(got_times[0] - t0) <= first_tol, (got_times[0], t0)
    for t, (t_ns, *_) in zip(got_times, frames):
        rel = t - got_times[0]
        assert abs(rel / TICK - round(rel / TICK)) * TICK <= tol, rel     # whole ticks of 10 ms
        assert abs(rel - (t_ns / 1e9 - t0)) <= tol
    span = got_times[-1] - got_times[0]
    assert 9.9 <= span <= 10.1 and abs(span - (frames[-1][0] - frames[0][0]) / 1e9) <= tol


@pytest.mark.parametrize("suffix", SUFFIXES)
def test_export_reads_back_with_python_can_in_simulated_time(suffix, run_log, tmp_path, opener):
    if suffix == ".mf4":
        pytest.importorskip("asammdf")
    log, frames, _ = run_log
    out = tmp_path / f"x{suffix}"
    p = opener("export", log, out)
    assert p.returncode == 0, p.stderr
    assert p.stderr == ""
    summary = p.stdout.strip().splitlines()
    assert len(summary) == 1 and f"exported {len(frames)} frames to {out}" in summary[0], p.stdout
    assert "simulated" in summary[0]
    msgs = _read_back(out)
    _check_frames([m.arbitration_id for m in msgs], [bytes(m.data) for m in msgs], [m.timestamp for m in msgs],
                  frames, suffix)
    assert _leftovers(tmp_path) == []


def test_mf4_reads_back_with_asammdf_itself(run_log, tmp_path, opener):
    asammdf = pytest.importorskip("asammdf")
    log, frames, _ = run_log
    out = tmp_path / "x.mf4"
    assert opener("export", log, out).returncode == 0
    mdf = asammdf.MDF(out)
    try:
        group = next(i for i, g in enumerate(mdf.groups) if any(c.name == "CAN_DataFrame.ID" for c in g.channels))
        ids = mdf.get("CAN_DataFrame.ID", group=group)
        lengths = mdf.get("CAN_DataFrame.DataLength", group=group).samples
        data = mdf.get("CAN_DataFrame.DataBytes", group=group).samples
        start = mdf.header.start_time.timestamp()
        times = [start + float(t) for t in ids.timestamps]
        _check_frames([int(i) for i in ids.samples], [bytes(row[:n]) for row, n in zip(data, lengths)], times,
                      frames, ".mf4")
        # the measurement starts at the first frame, not at the time of the export
        assert float(ids.timestamps[0]) == pytest.approx(0.0, abs=1e-6)
    finally:
        mdf.close()


def test_time_receive_gives_the_receive_time(run_log, tmp_path, opener):
    log, frames, receive = run_log
    out = tmp_path / "r.csv"
    p = opener("export", log, out, "--time", "receive")
    assert p.returncode == 0, p.stderr
    assert "receive time" in p.stdout
    got = [m.timestamp for m in _read_back(out)]
    assert len(got) == len(receive)
    assert max(abs(a - b / 1e9) for a, b in zip(got, receive)) <= 1e-6
    # on a lock-step log the receive time is the wall clock as the run went: not the ticks
    assert max(abs(a - t / 1e9) for a, (t, *_) in zip(got, frames)) > 10 * TICK


def test_round_trip_through_logconvert_replays_identical(run_log, tmp_path, opener, root):
    """.log -> python-can's logconvert -> .mcap (the project's plugin) -> opener replay."""
    log, frames, _ = run_log
    exported, back = tmp_path / "x.log", tmp_path / "y.mcap"
    assert opener("export", log, exported).returncode == 0
    env = dict(os.environ, PYTHONPATH=str(root))
    p = subprocess.run([sys.executable, "-m", "can.logconvert", str(exported), str(back)], capture_output=True,
                       text=True, timeout=120, env=env, cwd=root)
    assert p.returncode == 0, p.stderr
    assert len(list(iter_frames(back))) == len(frames)
    p = opener("replay", back)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "result: identical" in p.stdout


def test_a_truncated_log_exports_what_is_readable_and_says_where(run_log, tmp_path, opener):
    log, frames, _ = run_log
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(log.read_bytes()[:_after_first_chunk(log) + 5])   # (a 10 s log of one tick a message: 1-2 chunks)
    readable = list(iter_frames(cut))
    assert 0 < len(readable) <= len(frames)
    out = tmp_path / "cut.blf"
    p = opener("export", cut, out)
    assert p.returncode == 0, p.stderr
    assert f"exported {len(readable)} frames" in p.stdout
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "warning" in lines[0] and "truncated after" in lines[0], p.stderr
    assert "Traceback" not in p.stderr
    assert len(_read_back(out)) == len(readable)


def _after_first_chunk(log: Path) -> int:
    """The offset just after the log's first chunk record: a cut there leaves that chunk whole."""
    buf, off = log.read_bytes(), 8
    while buf[off] != 0x06:
        off += 9 + int.from_bytes(buf[off + 1:off + 9], "little")
    return off + 9 + int.from_bytes(buf[off + 1:off + 9], "little")


def _frame(fid, data, chan="vcan0", header=True, **flags) -> bytes:
    d = {"id": fid, "is_rtr": flags.get("rtr", False), "is_extended": flags.get("ext", False),
         "is_error": flags.get("err", False), "is_fd": flags.get("fd", False), "dlc": flags.get("dlc", len(data)),
         "data": base64.b64encode(data).decode()}
    if header:
        d["header"] = {"stamp": {"sec": 0, "nsec": 0}, "frame_id": chan}
    return json.dumps(d).encode()


@pytest.fixture(scope="module")
def kinds_log(tmp_path_factory):
    """A real-time-like log of every kind of frame, on two named buses and two others, one frame out of time order."""
    t0 = 1_700_000_000_123_456_789
    frames = [(0, _frame(0x10, bytes(range(8)))), (10, _frame(0x18DAF110, b"\x01\x02\x03", ext=True)),
              (20, _frame(0x20, bytes(range(12)), chan="vcan1", fd=True)), (30, _frame(0x30, b"", rtr=True, dlc=4)),
              (40, _frame(0x4, bytes(8), err=True)), (50, _frame(0x40, b"\xaa", header=False)),
              (45, _frame(0x41, b"\xbb", chan="a bus whose name is no interface"))]
    path = tmp_path_factory.mktemp("kinds") / "kinds.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD)
        w.start(profile="", library="test")
        c = w.register_channel("/can/raw", "json", w.register_schema("can_msgs/Frame", "jsonschema", b"{}"), {})
        for i, (ms, data) in enumerate(frames):
            w.add_message(c, log_time=t0 + ms * 1_000_000, publish_time=t0 + ms * 1_000_000, sequence=i, data=data)
        w.finish()
    return path


@pytest.mark.parametrize("suffix", SUFFIXES)
def test_every_kind_of_frame_and_bus(suffix, kinds_log, tmp_path, opener):
    if suffix == ".mf4":
        pytest.importorskip("asammdf")
    out = tmp_path / f"k{suffix}"
    p = opener("export", kinds_log, out)
    assert p.returncode == 0, p.stderr
    warnings = p.stderr.strip().splitlines()
    assert all(w.startswith("opener export: warning: ") for w in warnings), p.stderr
    assert any("1 frame earlier than the frame before" in w for w in warnings)
    data = [m for m in _read_back(out) if not m.is_error_frame]
    if suffix == ".trc":  # python-can's TRC has no error, remote or FD frames: said, not written
        assert "exported 4 frames" in p.stdout
        assert any("3 frames not written (1 CAN FD, 1 error, 1 remote)" in w for w in warnings), p.stderr
        assert [m.arbitration_id for m in data] == [0x10, 0x18DAF110, 0x40, 0x41]
        return
    assert "exported 7 frames" in p.stdout
    assert [m.arbitration_id for m in data] == [0x10, 0x18DAF110, 0x20, 0x30, 0x40, 0x41]
    ext, fd, rtr = data[1], data[2], data[3]
    assert ext.is_extended_id and bytes(ext.data) == b"\x01\x02\x03"
    assert bytes(fd.data) == bytes(range(12)) and rtr.is_remote_frame
    if suffix == ".csv":
        assert any("1 CAN FD frame written with their data but without the FD flag" in w for w in warnings)
    else:
        assert fd.is_fd
    # the two frames out of order in time: the later one at the time of the one before it
    assert data[5].timestamp == pytest.approx(data[4].timestamp, abs=1e-6)
    if suffix == ".log":   # interface names where they are ones; canN for the others
        assert [m.channel for m in data] == ["vcan0", "vcan0", "vcan1", "vcan0", "can2", "can3"]
    elif suffix in (".asc", ".blf"):   # numbered from 1 in the file (python-can reads them back from 0)
        assert [m.channel for m in data] == [0, 0, 1, 0, 2, 3]
        assert "channel 1 = vcan0, 2 = vcan1, 3 = (unnamed), 1 more" in p.stdout
    elif suffix == ".mf4":
        assert [m.channel for m in data] == [1, 1, 2, 1, 3, 4]


# -- refusals: one line, exit 2, nothing left behind --------------------------------------
def _refused(p, one_line_error, folder: Path, before: set, *fragments):
    assert p.returncode == 2, p.stdout + p.stderr
    one_line_error(p, *fragments)
    assert set(os.listdir(folder)) == before, "the refusal left a file behind"


def test_an_existing_out_is_refused_and_kept_unless_overwrite(run_log, tmp_path, opener, one_line_error):
    log, frames, _ = run_log
    out = tmp_path / "x.asc"
    out.write_text("mine\n")
    before = set(os.listdir(tmp_path))
    _refused(opener("export", log, out), one_line_error, tmp_path, before, str(out), "exists", "--overwrite")
    assert out.read_text() == "mine\n"
    p = opener("export", log, out, "--overwrite")
    assert p.returncode == 0, p.stderr
    assert len(_read_back(out)) == len(frames)
    assert _leftovers(tmp_path) == []


def test_unknown_suffix_lists_the_supported_ones(run_log, tmp_path, opener, one_line_error):
    log, _, _ = run_log
    before = set(os.listdir(tmp_path))
    for name in ("x.xyz", "x.mcap", "noext"):
        _refused(opener("export", log, tmp_path / name), one_line_error, tmp_path, before, name, *SUFFIXES)


def test_a_log_that_is_no_mcap_or_missing_is_refused(tmp_path, opener, one_line_error):
    junk = tmp_path / "junk.mcap"
    junk.write_text("not a log\n")
    before = set(os.listdir(tmp_path))
    _refused(opener("export", junk, tmp_path / "x.asc"), one_line_error, tmp_path, before, str(junk), "not an MCAP file")
    _refused(opener("export", tmp_path / "nope.mcap", tmp_path / "x.blf"), one_line_error, tmp_path, before,
             "nope.mcap", "cannot read log")


def test_out_in_a_missing_folder_or_under_a_file_or_a_folder_is_refused(run_log, tmp_path, opener, one_line_error):
    log, _, _ = run_log
    (tmp_path / "file").write_text("x")
    (tmp_path / "dir.asc").mkdir()
    before = set(os.listdir(tmp_path))
    _refused(opener("export", log, tmp_path / "nodir" / "x.asc"), one_line_error, tmp_path, before, "does not exist")
    _refused(opener("export", log, tmp_path / "file" / "x.asc"), one_line_error, tmp_path, before, "is not a folder")
    _refused(opener("export", log, tmp_path / "dir.asc"), one_line_error, tmp_path, before, "is a folder")
    assert os.listdir(tmp_path / "dir.asc") == []


def test_a_log_without_frames_is_refused(tmp_path, opener, one_line_error):
    empty = tmp_path / "silent.mcap"
    with open(empty, "wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="test")
        w.finish()
    before = set(os.listdir(tmp_path))
    _refused(opener("export", empty, tmp_path / "x.csv"), one_line_error, tmp_path, before, "no CAN frames")


def test_mf4_without_asammdf_says_what_to_install(run_log, tmp_path, root, one_line_error):
    # a fresh interpreter in which asammdf cannot be imported, as where it is not installed
    log, _, _ = run_log
    code = ("import sys; sys.modules['asammdf'] = None\n"
            "from vehicle_sim.commands import main\n"
            f"sys.exit(main(['export', {str(log)!r}, {str(tmp_path / 'x.mf4')!r}]))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=root,
                       env=dict(os.environ, PYTHONPATH=str(root)))
    assert p.returncode == 2
    one_line_error(p, "asammdf", "pip install 'opener-hil[mf4]'")
    assert os.listdir(tmp_path) == []


@pytest.fixture(scope="module")
def long_log(tmp_path_factory, opener):
    """120 s of NEDC: an export of it writes for a second or more, long enough to be caught
    writing (the 10 s log's export had become too quick to catch reliably: it failed so twice running)."""
    log = tmp_path_factory.mktemp("export_long") / "long.mcap"
    p = opener("run", "--no-reference", "--cycle", "NEDC", "--duration", "120", "--embedded", "--log", log,
               timeout=600)
    assert p.returncode == 0, p.stderr
    return log


@pytest.mark.parametrize("signum, status", [(signal.SIGTERM, 1), (signal.SIGINT, 130)])
def test_an_interrupted_export_leaves_the_old_file_and_no_part(signum, status, long_log, tmp_path, root):
    log = long_log
    out = tmp_path / "x.asc"
    out.write_text("mine\n")
    proc = subprocess.Popen([sys.executable, "-m", "vehicle_sim.commands", "export", str(log), str(out), "--overwrite"],
                            cwd=root, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _catch_writing(proc, tmp_path)
        proc.send_signal(signum)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == status, err
    assert "interrupted" in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert out.read_text() == "mine\n"
    assert _leftovers(tmp_path) == []
    assert os.listdir(tmp_path) == ["x.asc"]


def _export_process(root: Path, *args, prelude: str = "") -> subprocess.Popen:
    """``opener export ARGS`` in a fresh interpreter; PRELUDE: Python run before it."""
    code = (f"import sys\n{prelude}\nfrom vehicle_sim.commands import main\n"
            f"sys.exit(main({[str(a) for a in args]!r}))")
    return subprocess.Popen([sys.executable, "-c", code], cwd=root, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def _kill_while_writing(proc: subprocess.Popen, folder: Path) -> int:
    try:
        written = _catch_writing(proc, folder)
        proc.kill()   # SIGKILL: no handler, no finally
        proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    return written


@pytest.mark.parametrize("overwrite", [False, True])
def test_a_killed_export_leaves_nothing_and_the_next_one_succeeds(overwrite, long_log, run_log, tmp_path, root,
                                                                  opener):
    log, frames, _ = run_log
    out = tmp_path / "x.asc"
    before = []
    if overwrite:
        out.write_text("mine\n")
        before = ["x.asc"]
    args = ("export", long_log, out, *(["--overwrite"] if overwrite else []))
    written = _kill_while_writing(_export_process(root, *args), tmp_path)
    assert written >= 100_000
    # nothing under any name: not OUT, not a hidden temporary file
    assert sorted(os.listdir(tmp_path)) == before
    if overwrite:
        assert out.read_text() == "mine\n"
    p = opener("export", log, out, *(["--overwrite"] if overwrite else []))
    assert p.returncode == 0, p.stderr
    assert len(_read_back(out)) == len(frames)
    assert os.listdir(tmp_path) == ["x.asc"]


# as on a file system without O_TMPFILE (NFS, some FUSE ones) or another OS
_NO_TMPFILE = "from vehicle_sim.bench.logs import export\nexport._Unnamed.make = staticmethod(lambda folder: None)"


def test_without_o_tmpfile_the_next_export_removes_what_a_killed_one_left(long_log, run_log, tmp_path, root):
    log, frames, _ = run_log
    out = tmp_path / "x.asc"
    proc = _export_process(root, "export", long_log, out, prelude=_NO_TMPFILE)
    _kill_while_writing(proc, tmp_path)
    # the premise: written under a hidden name, which a SIGKILL leaves, naming the process
    left = _leftovers(tmp_path)
    assert len(left) == 1 and left[0].startswith(f".x.asc.{proc.pid}@"), left
    assert os.listdir(tmp_path) == left
    # one of a live process (pid 1), and one of another export's name: neither is touched
    live = left[0].replace(f".{proc.pid}@", ".1@")
    other = left[0].replace(".x.asc.", ".y.asc.")
    (tmp_path / live).write_text("")
    (tmp_path / other).write_text("")
    p = _export_process(root, "export", log, out, prelude=_NO_TMPFILE)
    stdout, stderr = p.communicate(timeout=120)
    assert p.returncode == 0, stderr
    assert f"exported {len(frames)} frames to {out}" in stdout
    assert len(_read_back(out)) == len(frames)
    assert sorted(os.listdir(tmp_path)) == sorted([live, other, "x.asc"])


# -- names with line breaks and terminal escapes: shown escaped, never raw ---------------------
_HOSTILE = ("a\nexported 0 frames to forged.asc", "b\rc", "d\x1b[2Je")


def _run_bytes(root: Path, *args) -> subprocess.CompletedProcess:
    """A fresh ``opener``, its output as the bytes it wrote (text mode would turn a CR into a line break)."""
    return subprocess.run([sys.executable, "-m", "vehicle_sim.commands", *map(str, args)], capture_output=True,
                          timeout=120, cwd=root)


def _no_control_bytes(b: bytes) -> bool:
    return all(c >= 0x20 and c != 0x7F for c in b.rstrip(b"\n")) and b.count(b"\n") <= 1


@pytest.mark.parametrize("suffix", [".asc", ".csv"])
def test_a_name_with_control_characters_is_shown_escaped(suffix, run_log, tmp_path, root):
    log, frames, _ = run_log
    name = "".join(_HOSTILE) + suffix
    out = tmp_path / name
    p = _run_bytes(root, "export", "--no-progress", log, out)
    assert p.returncode == 0, p.stderr
    assert p.stderr == b""
    assert p.stdout.count(b"\n") == 1 and _no_control_bytes(p.stdout), p.stdout
    shown = (f"$'{tmp_path}/a\\nexported 0 frames to forged.asc" + "b\\rcd\\e[2Je" + f"{suffix}'").encode()
    assert f"exported {len(frames)} frames to ".encode() + shown in p.stdout, p.stdout
    # the file has its name as given, and what is shown names it again in a shell
    assert os.listdir(tmp_path) == [name]
    back = subprocess.run(["bash", "-c", f"printf %s {shown.decode()}"], capture_output=True, timeout=10)
    assert back.stdout == os.fsencode(out)


def test_bad_input_with_control_characters_is_one_escaped_line(run_log, tmp_path, root):
    log, _, _ = run_log
    folder = tmp_path / "out"
    folder.mkdir()
    junk = tmp_path / ("junk" + "".join(_HOSTILE) + ".mcap")
    junk.write_text("not a log\n")
    existing = folder / ("e" + _HOSTILE[0] + ".asc")
    existing.write_text("mine\n")
    before, before_out = set(os.listdir(tmp_path)), set(os.listdir(folder))
    cases = [
        ((tmp_path / ("no" + "".join(_HOSTILE) + ".mcap"), folder / "x.asc"), b"cannot read log"),
        ((junk, folder / "x.asc"), b"not an MCAP file"),
        ((log, folder / ("x" + _HOSTILE[0] + ".xyz")), b"unknown format"),
        ((log, folder / ("nodir" + _HOSTILE[0]) / ("x" + _HOSTILE[2] + ".asc")), b"does not exist"),
        ((log, existing), b"exists: refusing to overwrite"),
    ]
    for (src, dst), said in cases:
        p = _run_bytes(root, "export", "--no-progress", src, dst)
        assert p.returncode == 2, (src, dst, p.stderr)
        assert p.stdout == b""
        assert p.stderr.startswith(b"opener export: error: $'") and said in p.stderr, p.stderr
        assert p.stderr.count(b"\n") == 1 and _no_control_bytes(p.stderr), p.stderr
        assert b"Traceback" not in p.stderr
    # nothing written, in OUT's folder or beside it
    assert set(os.listdir(tmp_path)) == before and set(os.listdir(folder)) == before_out
    assert existing.read_text() == "mine\n"


@pytest.mark.parametrize("name", ["plain.asc", "with space.asc", "it's.asc", "back\\slash\n.asc", "tab\t\x7f.asc",
                                  "\u00e9t\u00e9\u2028\u202e.asc", os.fsdecode(b"raw\xff\xfe.asc"), "", "-x"])
def test_shown_names_the_same_file_in_a_shell(name):
    from vehicle_sim.bench.logs.export import shown

    text = shown(name)
    assert text.isprintable()
    back = subprocess.run(["bash", "-c", f"printf %s {text}"], capture_output=True, timeout=10)
    assert back.stdout == os.fsencode(name), (name, text)
    if name == "plain.asc":
        assert text == name   # a safe name is shown as it is


def test_an_asc_file_starts_at_its_first_frame_to_the_millisecond(tmp_path):
    """python-can writes the header's milliseconds unpadded (".81" for 81 ms, read back as 810 ms):
    a measurement whose first frame is in the first 100 ms of a second must still start there."""
    from vehicle_sim.bench.logs.writers import AscWriter

    out = tmp_path / "x.asc"
    t0 = 1797446685.081
    w = AscWriter(str(out), t0)
    for k in range(3):
        w.on_message_received(can.Message(timestamp=t0 + 0.01 * k, arbitration_id=0x10 + k, data=bytes([k])))
    w.stop()
    got = [m.timestamp for m in can.LogReader(out, relative_timestamp=False)]
    assert [round(t - t0, 6) for t in got] == [0.0, 0.01, 0.02]
