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

It never blocks the writer: forwarding is ``Channel.log`` into the SDK's bounded
per-client queue (the oldest message is dropped for a client that cannot keep
up), and an error there is counted, never raised. The default bind is loopback
(``DEFAULT_ADDRESS``); serving on another interface takes an explicit HOST.
"""

from __future__ import annotations

import argparse
import ipaddress
import re
import time

import orjson

from dbc.errors import EXIT_USAGE, OpenerError
from vehicle_sim.bench.logs.mcap_log import EVENT_TOPIC, RAW_TOPIC, bus_channels, frame_records

RATE_HZ = 200.0
"""Messages a wall-clock second per topic, on average (the pacing rule above)."""
BURST = 50.0
"""Messages per topic that may pass at once after a pause (the token bucket's depth)."""
DEFAULT_HOST, DEFAULT_PORT = "127.0.0.1", 8765
DEFAULT_ADDRESS = f"{DEFAULT_HOST}:{DEFAULT_PORT}"
HINT = "Foxglove: Open connection > Foxglove WebSocket"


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


class LiveView:
    """A Foxglove WebSocket server on (host, port) and the tap that feeds it (module docstring).

    ``channel`` and ``message`` are the ``McapLog`` tap; ``add_bus`` and ``frame`` feed it
    without a recorder (a replay). ``close`` stops the server (idempotent)."""

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, rate_hz: float = RATE_HZ,
                 burst: float = BURST, name: str = "opener") -> None:
        import foxglove  # here: a run without --live never loads the SDK

        self._fg = foxglove
        self._ctx = foxglove.Context()  # its own: two views in one process never share a topic
        try:
            self._server = foxglove.start_server(name=name, host=host, port=port, context=self._ctx)
        except RuntimeError as exc:
            raise LiveViewError(f"live view: cannot serve on {host}:{port}: {_why(exc)}") from None
        self.host = host
        self.port = self._server.port
        self.rate_hz = float(rate_hz)
        self.burst = float(burst)
        # topic -> [channel, tokens, wall time of the last refill, never thinned]
        self._topics: dict[str, list] = {}
        self._codec = None
        self._bus_name = ""
        self.forwarded = 0
        self.thinned = 0
        self.errors = 0
        self._closed = False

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
        """One message of the log (any thread; the recorder's writer): forwarded or thinned, never raised.
        Two threads on one topic (a replay's sender and listener) may race on its bucket: at worst one
        message more passes."""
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
        try:
            s[0].log(data, log_time=log_time_ns)
            self.forwarded += 1
        except Exception:  # noqa: BLE001 - never the writer's problem
            self.errors += 1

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

    def close(self) -> None:
        """Stop the server (its clients are disconnected)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._server.stop()
        except Exception:  # noqa: BLE001 - stopping twice, or a server already gone
            pass

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def start(address: tuple[str, int] | None, say=print) -> LiveView | None:
    """A LiveView on ``address`` (None: none), its address said in one line (``say``)."""
    if address is None:
        return None
    live = LiveView(*address)
    say(live.banner)
    return live
