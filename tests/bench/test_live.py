"""The live view (``--live``): a run's log channels served over the Foxglove WebSocket protocol.

Real processes and real sockets: ``opener run --live`` as a subprocess, a WebSocket client
(the ``websockets`` package) that speaks the protocol as the Foxglove app does, and the
log read back afterwards - every message the client got is the log's message on that
topic at that log time. foxglove-sdk 0.30 accepts the protocol under its current
subprotocol name, ``foxglove.sdk.v1`` (the same protocol as ``foxglove.websocket.v1``,
which it refuses with HTTP 400). Every wait is bounded.
"""

from __future__ import annotations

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
from collections import Counter, defaultdict

import can
import orjson
import pytest

pytest.importorskip("foxglove")
websockets_sync = pytest.importorskip("websockets.sync.client")

from dbc.codec import default_codec  # noqa: E402
from vehicle_sim.bench.logs.live import BURST, RATE_HZ, LiveView, parse_address  # noqa: E402
from vehicle_sim.bench.logs.mcap_reader import iter_frames, iter_messages  # noqa: E402
from vehicle_sim.bench.logs.mcap_schema import EVENT_TOPIC, RAW_TOPIC, frame_records  # noqa: E402

SUBPROTOCOLS = ["foxglove.sdk.v1"]
TORQUE, INV_F = "/can/EM_TorqueCmd", "/can/INV_F_Status"
URL_LINE = re.compile(r"live view on (ws://\S+) \(Foxglove: Open connection > Foxglove WebSocket\)")


def _connect(url: str):
    # max_queue=None: what the test leaves unread never holds up the closing handshake
    return websockets_sync.connect(url, subprotocols=SUBPROTOCOLS, open_timeout=30, close_timeout=5, max_size=None,
                                   max_queue=None)


def _advertised(ws, topics: set[str], deadline: float) -> tuple[dict, dict[str, dict]]:
    """serverInfo, then the advertised channels by topic until ``topics`` are all there."""
    info: dict = {}
    chans: dict[str, dict] = {}
    while not topics <= chans.keys():
        msg = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
        assert isinstance(msg, str), "a binary message before the channels were advertised"
        op = json.loads(msg)
        if op["op"] == "serverInfo":
            info = op
        elif op["op"] == "advertise":
            chans.update({c["topic"]: c for c in op["channels"]})
    return info, chans


def _subscribe(ws, chans: dict[str, dict], topics: list[str]) -> dict[int, str]:
    subs = {i + 1: t for i, t in enumerate(topics)}
    ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": i, "channelId": chans[t]["id"]} for i, t in subs.items()]}))
    return subs


def _message_data(msg: bytes) -> tuple[int, int, bytes]:
    """A messageData frame: opcode 0x01, uint32 LE subscription id, uint64 LE log time (ns), payload."""
    assert msg[0] == 0x01, msg[:1]
    sid, t = struct.unpack_from("<IQ", msg, 1)
    return sid, t, bytes(msg[13:])


def _collect(ws, subs: dict[int, str], want: int, deadline: float, more=lambda: None) -> list[tuple[str, int, bytes]]:
    """(topic, log_time, payload) until every subscription delivered ``want`` (or the deadline);
    ``more()`` between receives (a feeder)."""
    got: list[tuple[str, int, bytes]] = []
    counts: Counter = Counter()
    while min(counts[t] for t in subs.values()) < want and time.monotonic() < deadline:
        more()
        try:
            msg = ws.recv(timeout=0.05)
        except TimeoutError:
            continue
        if isinstance(msg, str):
            continue  # a later advertise, a status
        sid, t, payload = _message_data(msg)
        got.append((subs[sid], t, payload))
        counts[subs[sid]] += 1
    return got


def _lines(stream, q: queue.Queue) -> None:
    for line in stream:
        q.put(line)
    q.put(None)


def test_a_run_serves_its_log_live_and_the_viewer_gets_a_subset_of_the_log(tmp_path, root):
    log = tmp_path / "live.mcap"
    t_start = time.monotonic()
    # SIG_DFL in the child (a shell's background job would hand it SIGINT ignored); its own session.
    proc = subprocess.Popen([sys.executable, "-m", "vehicle_sim.commands", "run", "--no-reference", "--cycle", "NEDC", "--embedded",
                             "--live", "127.0.0.1:0", "--log", str(log)],
                            cwd=root, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    out: queue.Queue = queue.Queue()
    err: list[str] = []
    threading.Thread(target=_lines, args=(proc.stderr, out), daemon=True).start()   # status lines: stderr
    err_thread = threading.Thread(target=lambda: err.extend(proc.stdout), daemon=True)
    err_thread.start()
    said: list[str] = []
    try:
        url = None
        deadline = time.monotonic() + 120  # a cold interpreter on a loaded machine
        while url is None and time.monotonic() < deadline:
            try:
                line = out.get(timeout=max(0.1, deadline - time.monotonic()))
            except queue.Empty:
                break
            if line is None:
                break
            said.append(line)
            m = URL_LINE.search(line)
            url = m.group(1) if m else None
        assert url is not None, "".join(said) + "".join(err)
        assert re.fullmatch(r"ws://127\.0\.0\.1:\d+", url) and not url.endswith(":0"), url
        with _connect(url) as ws:
            deadline = time.monotonic() + 60
            info, chans = _advertised(ws, {TORQUE, INV_F}, deadline)
            assert info.get("name") == "opener"
            assert chans[TORQUE]["encoding"] == "json" and chans[TORQUE]["schemaEncoding"] == "jsonschema"
            assert "torque_cmd_rear_nm" in json.loads(chans[TORQUE]["schema"])["properties"]
            subs = _subscribe(ws, chans, [TORQUE, INV_F])
            got = _collect(ws, subs, 40, time.monotonic() + 120)
        t_last = time.monotonic()
        os.kill(proc.pid, signal.SIGINT)  # the run stops early and still writes a complete log
        rc = proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    err_thread.join(timeout=10)
    assert rc == 130, "".join(err)  # Ctrl-C: the interrupted job's status (its report covers the part driven)
    counts = Counter(topic for topic, _, _ in got)
    assert counts[TORQUE] >= 40 and counts[INV_F] >= 40, counts
    # Paced: per topic at most BURST at once and RATE_HZ a second (since the channel was made, after t_start).
    for topic, n in counts.items():
        assert n <= BURST + RATE_HZ * (t_last - t_start) + 1, (topic, n)

    in_log: dict[tuple[str, int], list] = defaultdict(list)
    for topic, t, data in iter_messages(log, {TORQUE, INV_F}):
        in_log[(topic, t)].append(orjson.loads(data))
    assert log.read_bytes()[-8:] == b"\x89MCAP0\r\n"  # finished: the footer is there
    for topic, t, payload in got:
        assert orjson.loads(payload) in in_log[(topic, t)], (topic, t, payload)
    rear = [orjson.loads(p) for topic, _, p in got if topic == TORQUE]
    assert all("torque_cmd_rear_nm" in r for r in rear)
    assert len({t for topic, t, _ in got if topic == TORQUE}) > 1  # the log's times, advancing


@pytest.mark.parametrize("bad", ["nonsense", "127.0.0.1", "127.0.0.1:99999", "127.0.0.1:-1", "example.invalid:8765",
                                 "::1:8765", "[127.0.0.1]:8765", "127.0.0.1:"])
def test_a_bad_live_address_is_one_line_and_exit_2(bad, tmp_path, opener, one_line_error):
    log = tmp_path / "x.mcap"
    p = opener("run", "--cycle", "NEDC", "--embedded", "--duration", "1", f"--live={bad}", "--log", log)
    one_line_error(p, "--live", "HOST:PORT")
    assert p.returncode == 2 and not log.exists()


def test_live_addresses_that_are_taken():
    assert parse_address("127.0.0.1:8765") == ("127.0.0.1", 8765)
    assert parse_address("[::1]:0") == ("::1", 0)
    assert parse_address("localhost:9000") == ("localhost", 9000)
    assert parse_address("0.0.0.0:8765") == ("0.0.0.0", 8765)


def test_a_live_port_in_use_is_one_line_and_exit_2_before_anything_runs(tmp_path, opener, one_line_error):
    log = tmp_path / "x.mcap"
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        p = opener("run", "--cycle", "NEDC", "--embedded", "--duration", "1", "--live", f"127.0.0.1:{port}", "--log", log)
    one_line_error(p, f"127.0.0.1:{port}", "in use")
    assert p.returncode == 2 and not log.exists()


def test_replay_live_needs_realtime_and_a_good_address(golden, opener, one_line_error):
    one_line_error(opener("replay", golden, "--live"), "--live needs --realtime")
    p = opener("replay", golden, "--realtime", "-i", "virtual", "-c", "x", "--live", "nowhere")
    one_line_error(p, "--live", "HOST:PORT")
    assert p.returncode == 2


def _settled(live: LiveView, n: int, timeout: float = 10.0) -> None:
    """Until the view's forwarding thread has dealt with ``n`` messages (forwarded or thinned)."""
    deadline = time.monotonic() + timeout
    while live.forwarded + live.thinned + live.errors < n and time.monotonic() < deadline:
        time.sleep(0.005)


def test_the_pacing_rule_thins_per_topic_and_never_the_events():
    with LiveView("127.0.0.1", 0) as live:
        live.channel("/can/X", "X", {"type": "object"})
        live.channel(EVENT_TOPIC, "foxglove.Log", {"type": "object"})
        t0 = time.monotonic()
        for i in range(2000):
            live.message("/can/X", i, b"{}")
        elapsed = time.monotonic() - t0
        _settled(live, 2000)
        assert live.forwarded <= BURST + RATE_HZ * elapsed + 1 and live.thinned == 2000 - live.forwarded
        assert live.forwarded >= BURST and live.queue_full == 0
        before = live.forwarded
        for i in range(2000):
            live.message(EVENT_TOPIC, i, b"{}")
        _settled(live, 4000)
        assert live.forwarded == before + 2000  # /rig/events: every one
        time.sleep(0.05)  # the bucket refills in wall-clock time
        live.message("/can/X", 1, b"{}")
        _settled(live, 4001)
        assert live.forwarded == before + 2001
        live.message("/can/nobody", 1, b"{}")  # a topic never advertised: nothing, no error
        assert live.errors == 0


def test_the_writer_only_queues_and_a_full_queue_is_thinning():
    """``message`` costs the writer a bucket decision and an append: with the forwarder held
    (its share of the CPU used up), what finds the queue full is thinned and counted."""
    with LiveView("127.0.0.1", 0, queue_max=100, forward_share=0.01) as live:
        live.channel(EVENT_TOPIC, "foxglove.Log", {"type": "object"})
        t0 = time.perf_counter()
        for i in range(20000):
            live.message(EVENT_TOPIC, i, b"{}")
        per_message_s = (time.perf_counter() - t0) / 20000
        assert live.queue_full > 0 and live.thinned == live.queue_full
        _settled(live, 20000)
        assert live.forwarded + live.thinned == 20000 and live.errors == 0
    assert per_message_s < 20e-6, per_message_s  # (about 0.5 us; generous for a loaded machine)
    assert live.stopped is True


def test_frames_fed_to_a_live_view_reach_a_client_exactly_as_the_log_writes_them(golden):
    """The replay's path (no recorder): ``add_bus`` advertises the log's bus channels, ``frame``
    builds each frame's messages with the recorder's own ``frame_records``."""
    codec = default_codec()
    frames = [(fid, data) for _, fid, data, _ in iter_frames(golden)][:5000]
    sent: dict[tuple[str, int], bytes] = {}
    i = 0

    with LiveView("127.0.0.1", 0, rate_hz=1e6, burst=1e6) as live:
        live.add_bus(codec, "vcan-live")

        def feed() -> None:  # the subscription takes effect on the server's threads: feed until frames arrive
            nonlocal i
            for _ in range(5):
                fid, data = frames[i % len(frames)]
                t = 1_700_000_000_000_000_000 + i * 1_000_000
                raw, topic, dec = frame_records(codec, "vcan-live", t, fid, data)
                sent[(RAW_TOPIC, t)] = raw
                if dec is not None:
                    sent[(topic, t)] = dec
                live.frame(t, fid, data)
                i += 1

        with _connect(live.url) as ws:
            _, chans = _advertised(ws, {RAW_TOPIC, TORQUE}, time.monotonic() + 30)
            assert chans[RAW_TOPIC]["schemaName"] == "opener/CanFrames"
            subs = _subscribe(ws, chans, [RAW_TOPIC, TORQUE])
            got = _collect(ws, subs, 30, time.monotonic() + 60, feed)
    counts = Counter(topic for topic, _, _ in got)
    assert counts[RAW_TOPIC] >= 30 and counts[TORQUE] >= 30, counts
    for topic, t, payload in got:
        assert payload == sent[(topic, t)], (topic, t)
    assert b'"frame_id":"vcan-live"' in next(p for topic, _, p in got if topic == RAW_TOPIC)


def test_a_realtime_replay_feeds_its_frames_and_the_ecus_answers_into_the_live_view(golden):
    """replay_realtime with ``live``: the plant frames it sends (VEH_Pedals) and the ECU frames it
    receives (EM_TorqueCmd), on python-can's virtual bus with an ECU listening."""
    from firmware_py.core.calibration import load_calibration
    from firmware_py.core.energy_manager import EnergyManager
    from firmware_py.runtime import EcuRuntime
    from vehicle_sim.bench.logs.replay import replay_realtime

    pedals = "/can/VEH_Pedals"
    in_log: dict[str, list] = defaultdict(list)
    for topic, _, data in iter_messages(golden, {TORQUE, pedals}):
        in_log[topic].append(orjson.loads(data))
    ch = f"live-replay-{time.monotonic_ns()}"
    ecu_bus, rep_bus = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    rt = EcuRuntime(EnergyManager(load_calibration(), "BM13"), default_codec(), ecu_bus)
    ecu = threading.Thread(target=rt.run_lockstep, kwargs={"exit_on_stop": True}, daemon=True)
    ecu.start()
    result: dict = {}
    stop = threading.Event()
    with LiveView("127.0.0.1", 0) as live:
        def run_replay() -> None:
            result["cmp"], result["info"] = replay_realtime(golden, rep_bus, speed=5.0, stop=stop, collect_s=1.0,
                                                            live=live, bus_name=ch)

        replay = threading.Thread(target=run_replay, daemon=True)
        try:
            with _connect(live.url) as ws:
                replay.start()
                _, chans = _advertised(ws, {TORQUE, pedals}, time.monotonic() + 30)
                subs = _subscribe(ws, chans, [TORQUE, pedals])
                got = _collect(ws, subs, 30, time.monotonic() + 60)
        finally:
            stop.set()
            replay.join(timeout=30)
            rt.stop_event.set()
            ecu.join(timeout=5)
            ecu_bus.shutdown()
            rep_bus.shutdown()
    assert not replay.is_alive() and "cmp" in result
    counts = Counter(topic for topic, _, _ in got)
    assert counts[TORQUE] >= 30 and counts[pedals] >= 30, counts
    # The replayer is the plant to this ECU: a new freshness session, so the authenticated frames'
    # freshness and MAC are new; their signals are the log's.
    def signals(rec: dict) -> dict:
        return {k: v for k, v in rec.items() if not k.startswith("secoc_")}

    logged = {topic: [signals(r) for r in recs] for topic, recs in in_log.items()}
    for topic, _, payload in got:
        assert signals(orjson.loads(payload)) in logged[topic], (topic, payload)
