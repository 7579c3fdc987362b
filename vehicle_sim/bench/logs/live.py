"""A live view of a run: the log's channels served over the Foxglove WebSocket protocol (foxglove-sdk).

``LiveView`` is the ``tap`` of a ``McapLog``: the recorder tells it every channel it
registers (``channel``) and, from its writer thread, every message it writes
(``message``); the view forwards a subset of them, unchanged (the same JSON, the
same ``log_time``), to every client that subscribed - the Foxglove app's "Open
connection > Foxglove WebSocket". What a viewer gets is exactly a subset of the
log's messages. A replay (``opener replay --realtime --live``), which has no
recorder, feeds its frames in with ``frame``, built by the recorder's own
``frame_records``.

Pacing. A lock-step run's simulated time runs 10-25x faster than the wall clock,
so forwarding everything would swamp a viewer (and the machine the run is on).
The rule, per topic: a token bucket in wall-clock time, ``RATE_HZ`` = 200 messages a
second on average, in bursts of at most ``BURST`` = 50 (what a writer that was held up
for a moment delivers at once). A message that finds the bucket empty is not
forwarded (it is still in the log). ``/rig/events`` is never thinned.

* Real time (every DBC message at 100 Hz or less, /ecu/state at 100 Hz): no topic
  reaches 200/s, so nothing is thinned except ``/can/raw``, which carries every frame
  (about 1000/s) and shows 200 of them a second; each frame is also on its decoded
  topic, unthinned.
* Lock-step (10-25x: 1000-2500 ticks a second of wall time): each topic shows about
  200 messages a wall-clock second - every 5th to 12th tick of a 100 Hz message,
  evenly spaced.

The writer never does the SDK's work. ``message`` (on the writer's thread) decides
with the bucket and appends to a bounded queue (``QUEUE_MAX``); a message that finds
the queue full is thinned too, counted, never waited for. The view's own daemon thread
empties the queue into ``Channel.log``, whose cost grows with the clients (the SDK
copies each message into every subscriber's queue, and its runtime sends them): that
thread spends at most ``FORWARD_SHARE`` of each ``WINDOW_S`` doing it and sleeps the
rest, so a flood of clients costs the run a bounded share of a core and shows only as
more thinning. A client that cannot keep up loses the oldest messages of its own SDK
queue; an error there is counted, never raised.

Stopping. foxglove-sdk's ``server.stop()`` waits for every client to take its close
frame: one that never reads (a hostile client, a laptop gone to sleep) holds it for
ever, in native code, where the main thread would take no signal. ``close`` runs it on
a daemon thread and waits ``STOP_TIMEOUT_S`` at most; a server that has not stopped by
then is said in one line and left to the process's exit.

The default bind is loopback (``DEFAULT_ADDRESS``); serving on another interface takes
an explicit HOST, and is said in one line (who can now watch the run).
"""

from __future__ import annotations

import argparse
import ipaddress
import re
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import orjson

from dbc.common.errors import EXIT_USAGE, OpenerError
from vehicle_sim.bench.logs.mcap_schema import EVENT_TOPIC, RAW_TOPIC, bus_channels, frame_records

RATE_HZ = 200.0
"""Messages a wall-clock second per topic, on average (the pacing rule above)."""
BURST = 50.0
"""Messages per topic that may pass at once after a pause (the token bucket's depth)."""
QUEUE_MAX = 4096
"""Messages waiting for the forwarding thread; one more is thinned (about 2 s of every bucket at its rate)."""
WINDOW_S = 0.01
"""The forwarding thread's period: it wakes, forwards within its share, sleeps the rest."""
FORWARD_SHARE = 0.25
"""The part of each window the forwarding thread may spend in ``Channel.log``."""
STOP_TIMEOUT_S = 0.5
"""How long ``close`` waits for the SDK's server to stop (the rest of a run's teardown fits in its second)."""
DEFAULT_HOST, DEFAULT_PORT = "127.0.0.1", 8765
DEFAULT_ADDRESS = f"{DEFAULT_HOST}:{DEFAULT_PORT}"
HINT = "Foxglove: Open connection > Foxglove WebSocket"

Say = Callable[[str], None]


class LiveViewError(OpenerError, RuntimeError):
    """The live view cannot be served (the address is in use, not this machine's): one line, exit 2."""

    code = EXIT_USAGE


def parse_address(text: str) -> tuple[str, int]:
    """``HOST:PORT`` as (host, port): HOST an IP address (IPv6 in brackets, ``[::1]:8765``) or
    ``localhost``, PORT 0..65535 (0: a free port). A hostname is refused rather than looked up.
    ValueError (one line) otherwise."""
    want = f"{text!r:.60} is not HOST:PORT (e.g. {DEFAULT_ADDRESS}; HOST an IP address or localhost, PORT 0-65535)"
    host, sep, port = text.rpartition(":")
    if not sep or not port.isascii() or not port.isdigit() or int(port) > 65535:
        raise ValueError(want)
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
        if ":" not in host:
            raise ValueError(want)
    elif ":" in host:
        raise ValueError(want + " (an IPv6 address goes in brackets: [::1]:8765)")
    if host != "localhost":
        try:
            ipaddress.ip_address(host)
        except ValueError:
            raise ValueError(want) from None
    return host, int(port)


def address_arg(text: str) -> tuple[str, int]:
    """argparse ``type`` of ``--live``: ``parse_address``, its refusal as argparse's one line."""
    try:
        return parse_address(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def ws_url(host: str, port: int) -> str:
    return f"ws://[{host}]:{port}" if ":" in host else f"ws://{host}:{port}"


def _why(exc: Exception) -> str:
    """foxglove-sdk's "FoxgloveError: Failed to bind port: Address already in use (os error 98)" as
    "address already in use"."""
    text = str(exc).removeprefix("FoxgloveError: ").removeprefix("Failed to bind port: ")
    text = re.sub(r"\s*\(os error \d+\)$", "", text).strip() or type(exc).__name__
    return text[:1].lower() + text[1:]


def is_loopback(host: str) -> bool:
    """Whether only this machine can reach ``host`` (127.0.0.0/8, ::1, ::ffff:127.x, localhost)."""
    if host == "localhost":
        return True
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        return False
    mapped = getattr(ip, "ipv4_mapped", None)  # (3.11's is_loopback misses ::ffff:127.0.0.1)
    return ip.is_loopback or (mapped is not None and mapped.is_loopback)


def exposure_warning(host: str, port: int) -> str | None:
    """The line that says who can watch a run served on (host, port); None on loopback."""
    if is_loopback(host):
        return None
    where = f"this machine on port {port}" if ipaddress.ip_address(host).is_unspecified else f"{host} on port {port}"
    return (f"live view: bound to {ws_url(host, port).removeprefix('ws://')}, every host that can reach {where} "
            "can watch the run (and its bus frames); the protocol has no authentication")


class LiveView:
    """A Foxglove WebSocket server on (host, port) and the tap that feeds it (module docstring).

    ``channel`` and ``message`` are the ``McapLog`` tap; ``add_bus`` and ``frame`` feed it
    without a recorder (a replay). ``close`` stops the server (idempotent, bounded).
    ``say``: where its lines go at ``close`` (what was thinned, a server that would not stop);
    ``exposure``: the line that says who can watch, off loopback (``start`` says it)."""

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, rate_hz: float = RATE_HZ,
                 burst: float = BURST, name: str = "opener", say: Say | None = None, queue_max: int = QUEUE_MAX,
                 forward_share: float = FORWARD_SHARE, stop_timeout_s: float = STOP_TIMEOUT_S) -> None:
        import foxglove  # here: a run without --live never loads the SDK

        self._fg = foxglove
        self._say: Say = say or (lambda line: None)
        self._ctx = foxglove.Context()  # its own: two views in one process never share a topic
        try:
            self._server = foxglove.start_server(name=name, host=host, port=port, context=self._ctx)
        except RuntimeError as exc:
            raise LiveViewError(f"live view: cannot serve on {host}:{port}: {_why(exc)}") from None
        self.host = host
        self.port = self._server.port
        self.rate_hz = float(rate_hz)
        self.burst = float(burst)
        self.queue_max = int(queue_max)
        self.forward_share = min(1.0, max(0.01, float(forward_share)))
        self.stop_timeout_s = float(stop_timeout_s)
        # topic -> [channel, tokens, wall time of the last refill, never thinned]
        self._topics: dict[str, list] = {}
        # (channel, data, log_time): appended by the writer, taken by the forwarder (deque's
        # append and popleft are atomic; len() may be a message stale: at worst one more waits)
        self._queue: deque[tuple[Any, bytes, int]] = deque()
        self._codec = None
        self._bus_name = ""
        self.forwarded = 0
        self.thinned = 0
        self.queue_full = 0  # of ``thinned``: the forwarder was behind (clients cost more than its share)
        self.errors = 0
        self.stopped: bool | None = None  # after close: whether the SDK's server stopped in time
        self._closed = False
        self._stop_forwarding = threading.Event()
        self._forwarder = threading.Thread(target=self._forward, name="live-view", daemon=True)
        self._forwarder.start()
        self.exposure = exposure_warning(host, self.port)

    @property
    def url(self) -> str:
        return ws_url(self.host, self.port)

    @property
    def banner(self) -> str:
        """The one line that says where to connect."""
        return f"live view on {self.url} ({HINT})"

    # -- the McapLog tap -----------------------------------------------------------------
    def channel(self, topic: str, schema_name: str, schema: dict) -> None:
        """Advertise ``topic`` (JSON messages, ``schema`` a JSON schema); a topic seen before is kept."""
        if topic in self._topics or self._closed:
            return
        try:
            ch = self._fg.Channel(topic, message_encoding="json", context=self._ctx,
                                  schema=self._fg.Schema(name=schema_name, encoding="jsonschema", data=orjson.dumps(schema)))
        except Exception:  # noqa: BLE001 - the view is an extra: a channel it cannot make is not shown
            self.errors += 1
            return
        self._topics[topic] = [ch, self.burst, time.monotonic(), topic == EVENT_TOPIC]

    def message(self, topic: str, log_time_ns: int, data: bytes) -> None:
        """One message of the log (any thread; the recorder's writer): queued for the forwarder or
        thinned, never waited for, never raised. Two threads on one topic (a replay's sender and
        listener) may race on its bucket: at worst one message more passes."""
        s = self._topics.get(topic)
        if s is None:
            return
        if not s[3]:
            now = time.monotonic()
            tokens = s[1] + (now - s[2]) * self.rate_hz
            if tokens > self.burst:
                tokens = self.burst
            s[2] = now
            if tokens < 1.0:
                s[1] = tokens
                self.thinned += 1
                return
            s[1] = tokens - 1.0
        if len(self._queue) >= self.queue_max:
            self.thinned += 1
            self.queue_full += 1
            return
        self._queue.append((s[0], data, log_time_ns))

    def _forward(self) -> None:
        """The forwarding thread: ``Channel.log`` within ``forward_share`` of every window."""
        q, stop = self._queue, self._stop_forwarding
        busy_s = WINDOW_S * self.forward_share
        clock = time.perf_counter
        while True:
            start = clock()
            until = start + busy_s
            while q and clock() < until:
                ch, data, t = q.popleft()
                try:
                    ch.log(data, log_time=t)
                    self.forwarded += 1
                except Exception:  # noqa: BLE001 - a channel the SDK refuses is the view's problem only
                    self.errors += 1
            # The window's rest asleep, also when the SDK took longer (a late window is not made up).
            if stop.wait(max(WINDOW_S - (clock() - start), WINDOW_S * (1.0 - self.forward_share))):
                return

    # -- without a recorder (a replay) ---------------------------------------------------------
    def add_bus(self, codec, bus_name: str = "can0") -> None:
        """Advertise the bus's channels (/can/raw, /can/<Message>) for ``frame``."""
        self._codec, self._bus_name = codec, bus_name
        for topic, schema_name, schema in bus_channels(codec):
            self.channel(topic, schema_name, schema)

    def frame(self, t_ns: int, fid: int, data: bytes, ext: bool = False, err: bool = False, fd: bool = False,
              rtr: bool = False) -> None:
        """A frame on the bus at ``t_ns``, as a recorder writes it (``frame_records``): /can/raw, /can/<Message>."""
        if self._codec is None:
            return
        try:
            raw, topic, dec = frame_records(self._codec, self._bus_name, t_ns, fid, bytes(data), ext, err, fd, rtr)
        except Exception:  # noqa: BLE001
            self.errors += 1
            return
        self.message(RAW_TOPIC, t_ns, raw)
        if dec is not None:
            self.message(topic, t_ns, dec)

    @property
    def summary(self) -> str:
        """One line: what the viewers were sent and what only the log has."""
        line = f"live view: {self.forwarded} messages forwarded, {self.thinned} thinned (in the log only)"
        if self.queue_full:
            line += f", {self.queue_full} of them because the clients cost more than the view's share of the CPU"
        return line + (f", {self.errors} errors" if self.errors else "")

    def close(self) -> None:
        """Stop forwarding and the server (its clients are disconnected), in ``stop_timeout_s`` at most
        whatever the clients do; say what was forwarded and thinned."""
        if self._closed:
            return
        self._closed = True
        t_end = time.monotonic() + self.stop_timeout_s
        self._stop_forwarding.set()
        self._forwarder.join(timeout=self.stop_timeout_s / 4)  # mid-window: one Channel.log at most
        self._queue.clear()
        done = threading.Event()

        def stop() -> None:
            try:
                self._server.stop()
            except Exception:  # noqa: BLE001 - stopping twice, or a server already gone
                pass
            done.set()

        # A daemon: a server that never stops does not keep the process; the wait takes signals.
        threading.Thread(target=stop, name="live-view-stop", daemon=True).start()
        self.stopped = done.wait(max(0.0, t_end - time.monotonic()))
        self._say(self.summary)
        if not self.stopped:
            self._say(f"live view: the server did not stop within {self.stop_timeout_s:g} s (a client that does "
                      "not read); left to stop with the process")

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def start(address: tuple[str, int] | None, say: Say = print) -> LiveView | None:
    """A LiveView on ``address`` (None: none), its address said in one line (``say``), then, off
    loopback, who can watch."""
    if address is None:
        return None
    live = LiveView(*address, say=say)
    say(live.banner)
    if live.exposure:
        say(live.exposure)
    return live
