"""The live view against clients that do not play along: it never holds up the run.

Real processes, real sockets, loopback only: ``opener run --live 127.0.0.1:0`` as a
subprocess and ``websockets`` clients on it. A *stalled* viewer connects, subscribes to
every channel and then never reads (a one-message client queue and a small receive buffer:
its TCP window closes), as a laptop gone to sleep does; foxglove-sdk's ``server.stop()``
waits for such a client for ever. The run must end as it would without ``--live``: its
report, exit 0, within a second of its last tick; on SIGINT exit 130 within a second.
A flood of clients must cost only thinned live messages, never a recorded frame.

The end of a run is read from its log: the last message's publish time is the wall-clock
time it was received (a lock-step log's publish time), the last tick's frames among them.
Every wait is bounded.
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import queue
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

pytest.importorskip("foxglove")
websockets_sync = pytest.importorskip("websockets.sync.client")
websockets_exceptions = pytest.importorskip("websockets.exceptions")

from vehicle_sim.bench.logs.live import LiveView  # noqa: E402
from vehicle_sim.bench.logs.mcap_reader import iter_messages  # noqa: E402
from vehicle_sim.bench.logs.mcap_schema import EVENT_TOPIC  # noqa: E402

SUBPROTOCOLS = ["foxglove.sdk.v1"]
URL_LINE = re.compile(r"live view on (ws://\S+) \(Foxglove")
SUMMARY = re.compile(r"live view: (\d+) messages forwarded, (\d+) thinned")
NOT_STOPPED = "live view: the server did not stop within"
ENDED_WITHIN_S = 1.0  # the brief's bound: run end -> process exit
RUN = ["run", "--embedded", "--cycle", "nedc", "--duration", "20", "--no-reference", "--no-progress", "--json"]


class Run:
    """``opener run ... --live 127.0.0.1:0 --json`` as a subprocess; stderr line by line (the
    view's lines go there under --json), stdout (the JSON report) whole."""

    def __init__(self, root: Path, log: Path, *extra: str, address: str = "127.0.0.1:0") -> None:
        self.log = log
        # SIG_DFL in the child (a shell's background job would hand it SIGINT ignored); its own session.
        self.proc = subprocess.Popen([sys.executable, "-m", "vehicle_sim.commands", *RUN, "--live", address,
                                      "--log", str(log), *extra],
                                     cwd=root, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     start_new_session=True,
                                     preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        self.lines: queue.Queue[str | None] = queue.Queue()
        self.err: list[str] = []
        self.out = ""
        self.exited_at: float | None = None  # wall clock (time.time), as the log's publish times
        threading.Thread(target=self._read_err, daemon=True).start()
        self._out_thread = threading.Thread(target=self._read_out, daemon=True)
        self._out_thread.start()
        self._wait_thread = threading.Thread(target=self._wait, daemon=True)
        self._wait_thread.start()

    def _read_err(self) -> None:
        for line in self.proc.stderr:
            self.err.append(line)
            self.lines.put(line)
        self.lines.put(None)

    def _read_out(self) -> None:
        self.out = self.proc.stdout.read()

    def _wait(self) -> None:
        self.proc.wait()  # (blocking in its own thread: the exit time to the millisecond)
        self.exited_at = time.time()

    def url(self, timeout: float = 120.0) -> str:
        """The banner's URL (a cold interpreter on a loaded machine: a generous bound)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=max(0.1, deadline - time.monotonic()))
            except queue.Empty:
                break
            if line is None:
                break
            m = URL_LINE.search(line)
            if m:
                return m.group(1)
        raise AssertionError("no live view banner: " + "".join(self.err))

    def finish(self, timeout: float = 120.0) -> tuple[int, dict]:
        self._wait_thread.join(timeout)
        if self.proc.poll() is None:
            self.kill()
            raise AssertionError("the run did not end: " + "".join(self.err))
        self._out_thread.join(10)
        return self.proc.returncode, json.loads(self.out)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)

    @property
    def stderr(self) -> str:
        return "".join(self.err)

    def last_tick_at(self) -> float:
        """The wall-clock time the log's last message was received (seconds since the epoch)."""
        return max(t for _, t, _ in iter_messages(self.log, publish_time=True)) / 1e9


def _ports_listening_here() -> set[int]:
    """The TCP ports this process's own sockets listen on (/proc/net/tcp{,6}, matched by inode)."""
    inodes = set()
    for fd in os.listdir("/proc/self/fd"):
        with contextlib.suppress(OSError):
            link = os.readlink(f"/proc/self/fd/{fd}")
            if link.startswith("socket:["):
                inodes.add(link[8:-1])
    ports = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with contextlib.suppress(OSError), open(table) as fh:
            for row in list(fh)[1:]:
                f = row.split()
                if f[3] == "0A" and f[9] in inodes:   # 0A: LISTEN
                    ports.add(int(f[1].rsplit(":", 1)[1], 16))
    return ports


def _advertised(ws, deadline: float) -> dict[str, int]:
    """Channel ids by topic, from the advertisements (one per channel, as the recorder makes
    them) until the last of a run's channels, /rig/events."""
    chans: dict[str, int] = {}
    while EVENT_TOPIC not in chans:
        op = json.loads(ws.recv(timeout=max(0.1, deadline - time.monotonic())))
        if op["op"] == "advertise":
            chans.update({c["topic"]: c["id"] for c in op["channels"]})
    return chans


def _subscribe_all(ws, chans: dict[str, int]) -> None:
    ws.send(json.dumps({"op": "subscribe",
                        "subscriptions": [{"id": i, "channelId": c} for i, c in enumerate(chans.values(), 1)]}))


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    buf = b""
    while len(buf) < n:
        got = sock.recv(n - len(buf))
        if not got:
            raise ConnectionError("the server closed the connection")
        buf += got
    return buf


def _frame(sock: socket.socket) -> tuple[int, bytes]:
    """One server frame (unmasked): (opcode, payload)."""
    b0, b1 = _recv_exact(sock, 2)
    n = b1 & 0x7F
    if n == 126:
        n = struct.unpack(">H", _recv_exact(sock, 2))[0]
    elif n == 127:
        n = struct.unpack(">Q", _recv_exact(sock, 8))[0]
    return b0 & 0x0F, _recv_exact(sock, n)


def _send_text(sock: socket.socket, text: str) -> None:
    """One masked text frame, as a client must send it."""
    payload = text.encode()
    n = len(payload)
    length = bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + struct.pack(">H", n) if n < 65536 \
        else bytes([0x80 | 127]) + struct.pack(">Q", n)
    mask = os.urandom(4)
    sock.sendall(b"\x81" + length + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload)))


def _stalled_viewer(url: str, timeout: float = 60.0) -> socket.socket:
    """A raw-socket client: the handshake, a subscription to every channel, its first message
    (they flow), then never another recv - nothing in it reads, or answers a close; a 4 KiB
    receive buffer, so its window closes at once. The caller closes the socket."""
    host, port = url.removeprefix("ws://").rsplit(":", 1)
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # (before connect: the window it offers)
    sock.settimeout(timeout)
    try:
        sock.connect((host, int(port)))
        key = base64.b64encode(os.urandom(16)).decode()
        sock.sendall((f"GET / HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                      f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                      f"Sec-WebSocket-Protocol: {SUBPROTOCOLS[0]}\r\n\r\n").encode())
        head = b""
        while not head.endswith(b"\r\n\r\n"):
            head += _recv_exact(sock, 1)
        assert b" 101 " in head.split(b"\r\n", 1)[0], head
        chans: dict[str, int] = {}
        while EVENT_TOPIC not in chans:  # (the last of a run's channels; ``_advertised``)
            op, data = _frame(sock)
            if op == 1 and (m := json.loads(data)).get("op") == "advertise":
                chans.update({c["topic"]: c["id"] for c in m["channels"]})
        _send_text(sock, json.dumps({"op": "subscribe", "subscriptions": [{"id": i, "channelId": c}
                                                                           for i, c in enumerate(chans.values(), 1)]}))
        while _frame(sock)[0] != 2:
            pass
    except BaseException:
        sock.close()
        raise
    return sock


@pytest.mark.slow
def test_a_viewer_that_never_reads_does_not_hold_up_the_end_of_the_run(tmp_path, root):
    run = Run(root, tmp_path / "stalled.mcap")
    ws = None
    try:
        ws = _stalled_viewer(run.url())
        rc, rep = run.finish()
    finally:
        run.kill()
        if ws is not None:
            ws.close()
    took = run.exited_at - run.last_tick_at()
    assert rc == 0, run.stderr
    assert rep["recorded_frames"] == rep["plant_tx_frames"] + rep["ecu_tx_frames"], rep
    assert not rep.get("stopped_early"), rep
    assert took < ENDED_WITHIN_S, (took, run.stderr)
    print(f"stalled viewer: exit {took:.2f} s after the last tick; SDK stop held: {NOT_STOPPED in run.stderr}")


@pytest.mark.slow
def test_sigint_with_a_stalled_viewer_ends_the_run_as_without_live(tmp_path, root):
    run = Run(root, tmp_path / "sigint.mcap")
    ws = None
    try:
        ws = _stalled_viewer(run.url())
        time.sleep(0.2)  # mid-run: its window has closed (the run takes about 2 s)
        assert run.proc.poll() is None, run.stderr
        sent = time.time()
        os.kill(run.proc.pid, signal.SIGINT)
        rc, rep = run.finish()
    finally:
        run.kill()
        if ws is not None:
            ws.close()
    took = run.exited_at - sent
    assert rc == 130, run.stderr  # Ctrl-C: the interrupted job's status, its report printed
    assert rep["stopped_early"], rep
    assert took < ENDED_WITHIN_S, (took, run.stderr)
    print(f"SIGINT with a stalled viewer: exit 130 {took:.2f} s after the signal")


CLIENTS = 200


@pytest.mark.slow
def test_a_flood_of_viewers_costs_thinned_live_messages_never_a_recorded_frame(tmp_path, root):
    run = Run(root, tmp_path / "flood.mcap")
    clients = []
    with contextlib.ExitStack() as stack:
        try:
            url = run.url()
            deadline = time.monotonic() + 60
            t0 = time.monotonic()
            for _ in range(CLIENTS):  # each subscribes to everything, then is left to the socket's buffers
                try:
                    ws = stack.enter_context(websockets_sync.connect(url, subprotocols=SUBPROTOCOLS, open_timeout=30,
                                                                     close_timeout=0.1, max_size=None, max_queue=4))
                    clients.append(ws)
                    _subscribe_all(ws, _advertised(ws, deadline))
                except (OSError, websockets_exceptions.ConnectionClosed, websockets_exceptions.InvalidHandshake):
                    # the run ended (its server with it) before the crowd was complete, or the server
                    # closed a handshake it had no room for: either way the crowd is what it is
                    break
                if run.proc.poll() is not None:
                    break
            subscribed_s = time.monotonic() - t0
            rc, rep = run.finish()
        finally:
            run.kill()
            for ws in clients:
                ws.socket.close()  # (the server has gone: no closing handshake to wait for)
    assert rc == 0, run.stderr
    assert len(clients) >= 20, (len(clients), run.stderr)  # (the run did not end before a crowd subscribed)
    assert rep["recorded_frames"] == rep["plant_tx_frames"] + rep["ecu_tx_frames"], rep
    m = SUMMARY.search(run.stderr)
    assert m, run.stderr
    forwarded, thinned = int(m.group(1)), int(m.group(2))
    assert forwarded > 0 and thinned > 0, run.stderr
    print(f"{len(clients)} clients: frames sent {rep['plant_tx_frames'] + rep['ecu_tx_frames']}, recorded "
          f"{rep['recorded_frames']}; live {forwarded} forwarded, {thinned} thinned; wall {rep['wall_s']:.2f} s, "
          f"all subscribed after {subscribed_s:.2f} s")


def test_binding_beyond_loopback_says_who_can_watch(tmp_path, root):
    """0.0.0.0 with port 0: nothing outside this machine reaches it; only the line is checked."""
    from vehicle_sim.bench.logs import live

    said: list[str] = []
    view = live.start(("0.0.0.0", 0), said.append)
    try:
        assert len(said) == 2 and URL_LINE.search(said[0]), said
        port = view.port
        assert said[1] == (f"live view: bound to 0.0.0.0:{port}, every host that can reach this machine on port "
                           f"{port} can watch the run (and its bus frames); the protocol has no authentication")
    finally:
        view.close()
    assert live.exposure_warning("192.168.1.5", 8765).startswith(
        "live view: bound to 192.168.1.5:8765, every host that can reach 192.168.1.5 on port 8765 can watch")
    assert live.exposure_warning("::", 8765).startswith("live view: bound to [::]:8765, every host")
    for host in ("127.0.0.1", "127.1.2.3", "::1", "localhost", "::ffff:127.0.0.1"):
        assert live.exposure_warning(host, 8765) is None, host


@pytest.mark.slow
def test_a_run_bound_beyond_loopback_warns_on_stderr(tmp_path, opener):
    p = opener("run", "--embedded", "--cycle", "NEDC", "--duration", "1", "--no-reference", "--no-progress", "--json",
               "--live", "0.0.0.0:0", "--log", tmp_path / "x.mcap")
    assert p.returncode == 0, p.stderr
    warned = [line for line in p.stderr.splitlines() if "every host that can reach this machine" in line]
    assert len(warned) == 1 and warned[0].startswith("opener run: live view: bound to 0.0.0.0:"), p.stderr


def test_close_is_bounded_whatever_a_client_does_and_the_process_still_exits(tmp_path, root):
    """In a process of its own: a view, a stalled viewer, messages, ``close`` (bounded), then the
    interpreter's exit - which must not wait for the SDK's stop left on its daemon thread."""
    script = tmp_path / "view.py"
    script.write_text(f"""
import sys, time
sys.path.insert(0, {str(root)!r})
from vehicle_sim.bench.logs.live import LiveView
from tests.bench.test_live_hostile import _stalled_viewer
said = []
view = LiveView("127.0.0.1", 0, say=said.append)
view.channel("/rig/events", "foxglove.Log", {{"type": "object"}})
import threading
stop = threading.Event()
def feed():
    i = 0
    while not stop.is_set():
        view.message("/rig/events", i, b'{{"x":"' + b"a" * 4000 + b'"}}')
        i += 1
        time.sleep(0.0002)
threading.Thread(target=feed, daemon=True).start()
ws = _stalled_viewer(view.url)
time.sleep(1.0)
t = time.monotonic()
view.close()
print("close", time.monotonic() - t, view.stopped, said, flush=True)
stop.set()
print("exit", time.time(), flush=True)
""")
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, str(script)], cwd=root, capture_output=True, text=True, timeout=60)
    exited = time.time()
    assert p.returncode == 0, p.stderr
    close_line = next(line for line in p.stdout.splitlines() if line.startswith("close "))
    close_s, stopped = float(close_line.split()[1]), close_line.split()[2]
    assert stopped == "False" and NOT_STOPPED in close_line, p.stdout  # the client held the stop
    # the spec's bound, 1 s (the view waits STOP_TIMEOUT_S, 0.5 s, by design; the rest is the scheduler's
    # beside a second job): a stop that waited for the client would take the subprocess's 60 s
    assert close_s < 1.0, close_s
    exit_at = float(next(line for line in p.stdout.splitlines() if line.startswith("exit ")).split()[1])
    assert exited - exit_at < 1.0, (exited - exit_at, time.monotonic() - t0)


def test_close_with_no_client_stops_the_server(tmp_path):
    with LiveView("127.0.0.1", 0) as view:
        port = view.port
    assert view.stopped is True
    # No socket of this process listens on the port any more, within a moment: the SDK's ``stop()``
    # returns when its runtime has been told, and the runtime drops the listener on its own thread
    # (once in CI it was still listed on the first look). Not "a connection is refused": beside a
    # second test job another server may have been given the same free port since.
    deadline = time.monotonic() + 2.0
    while port in _ports_listening_here() and time.monotonic() < deadline:
        time.sleep(0.01)
    assert port not in _ports_listening_here()
