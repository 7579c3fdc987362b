"""The fault-injection layer (dbc/bus/faults.py): its syntax, its errors, and what each kind does to real frames."""

import errno
import math
import subprocess
import sys

import can
import pytest

from dbc.bus.faults import Fault, FaultError, load_scenario, parse_fault
from dbc.bus.faulty import FaultyBus
from dbc.bus.frames import SendStats, recv_or_none, send_with_retry
from dbc.bus.keys import session_pair
from dbc.bus.opening import rx_queue_drops
from dbc.codec import default_codec
from dbc.e2e import E2EReceiver

CODEC = default_codec()
PEDALS = CODEC["VEH_Pedals"]


def test_spec_syntax():
    f = parse_fault("drop:VEH_Pedals@15-16", CODEC)
    assert f == Fault("drop", "VEH_Pedals", 15.0, 16.0, {})
    g = parse_fault("noise@5,rate=100,seed=3", CODEC)
    assert (g.kind, g.start_s, g.end_s, g.params) == ("noise", 5.0, math.inf, {"rate": 100.0, "seed": 3.0})
    assert parse_fault(g.describe(), CODEC) == g
    assert parse_fault("kill:ecu", CODEC).active(0.0)


@pytest.mark.parametrize("spec, says", [
    ("explode:VEH_Pedals", "unknown kind 'explode'"),
    ("drop:VEH_Nothing@1", "no message 'VEH_Nothing'"),
    ("freeze:no_such_signal", "no signal 'no_such_signal'"),
    ("drop:VEH_Pedals@5-2", "not after the start"),
    ("drop:VEH_Pedals@soon", "start must be a number"),
    ("delay:VEH_Pedals@1,ms", "expected key=value"),
    ("kill:bus", "needs a node"),
    ("busdown:VEH_Pedals", "takes no target"),
])
def test_bad_specs_are_one_line_errors(spec, says):
    with pytest.raises(FaultError, match=says) as e:
        parse_fault(spec, CODEC)
    assert "\n" not in str(e.value)


def test_scenario_file(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text('[[fault]]\nkind = "drop"\ntarget = "VEH_Pedals"\nstart_s = 15\nend_s = 16\n'
                 '[[fault]]\nkind = "delay"\ntarget = "INV_F_Status"\nstart_s = 20\nms = 30\n')
    a, b = load_scenario(p, CODEC)
    assert a == Fault("drop", "VEH_Pedals", 15.0, 16.0, {}) and b.params == {"ms": 30.0} and b.end_s == math.inf


@pytest.mark.parametrize("text, says", [
    ("[[fault]]\nkind = 'drop'\ntarget = 'VEH_Pedals'\nstart_s = 'x'\n", "start_s must be a number"),
    ("[[fault]\n", "not valid TOML"),
    ("[other]\nx = 1\n", "expected one or more"),
    ("[[fault]]\ntarget = 'VEH_Pedals'\n", "needs a kind"),
])
def test_bad_scenario_files_are_one_line_errors(tmp_path, text, says):
    p = tmp_path / "s.toml"
    p.write_text(text)
    with pytest.raises(FaultError, match=says):
        load_scenario(p, CODEC)
    with pytest.raises(FaultError, match="cannot read"):
        load_scenario(tmp_path / "missing.toml", CODEC)


# -- on a real (virtual) bus -------------------------------------------------------------
class Pair:
    """A faulty sender and a plain receiver on one python-can virtual channel; the sender's clock is set by hand."""

    def __init__(self, specs, node="plant"):
        ch = f"faults-{id(self)}"
        self.t = 0.0
        self.tx = FaultyBus(can.Bus(interface="virtual", channel=ch), [parse_fault(s, CODEC) for s in specs], node,
                            CODEC, lambda: self.t, embedded=True)
        self.rx = can.Bus(interface="virtual", channel=ch)
        self.counter = 0
        self.plant, self.ecu = session_pair(CODEC)  # the sender's SecOC and a receiver's
        self.tx.secoc = self.plant

    def send(self, values=None, t=None, name="VEH_Pedals"):
        if t is not None:
            self.t = t
        m = CODEC[name]
        data = m.encode(values or {"accel_pedal_pct": 30.0, "brake_pedal_pct": 0.0}, self.counter)
        if m.secured:
            data = self.plant.sign(m, data)
        self.counter = (self.counter + 1) % 16
        self.tx.send(can.Message(arbitration_id=m.frame_id, data=data, is_extended_id=False))

    def received(self):
        out = []
        while (msg := self.rx.recv(timeout=0.0)) is not None:
            out.append(msg)
        return out

    def close(self):
        self.tx.shutdown()
        self.rx.shutdown()


@pytest.fixture
def pair():
    made = []

    def make(specs, node="plant"):
        made.append(Pair(specs, node))
        return made[-1]

    yield make
    for p in made:
        p.close()


def test_drop_only_inside_its_window(pair):
    p = pair(["drop:VEH_Pedals@1-2"])
    for t in (0.5, 1.0, 1.5, 2.0):
        p.send(t=t)
    assert len(p.received()) == 2 and p.tx.stats.dropped == 2


def test_duplicate_is_rejected_by_the_receivers_counter_check(pair):
    p = pair(["duplicate:VEH_Pedals"])
    p.send()
    got = p.received()
    rx = E2EReceiver(PEDALS, p.ecu)
    assert len(got) == 2 and [rx.check(bytes(m.data)) for m in got] == [None, "stale"]  # authenticated: a replay
    q = pair(["duplicate:BMS_Status"])
    q.send({"battery_voltage_v": 300.0, "battery_soc_pct": 50.0}, name="BMS_Status")
    rx = E2EReceiver(CODEC["BMS_Status"])
    assert [rx.check(bytes(m.data)) for m in q.received()] == [None, "counter_repeat"]  # E2E: a repeated counter


@pytest.mark.parametrize("kind, name, why", [("badcrc", "BMS_Status", "crc"), ("corrupt", "BMS_Status", "crc"),
                                             ("badcrc", "VEH_Pedals", "bad_mac"), ("corrupt", "VEH_Pedals", "bad_mac")])
def test_damaged_frames_fail_the_check(pair, kind, name, why):
    p = pair([f"{kind}:{name}"])
    m = CODEC[name]
    for _ in range(20):
        p.send({"accel_pedal_pct": 30.0, "battery_voltage_v": 300.0, "battery_soc_pct": 50.0}, name=name)
    rx = E2EReceiver(m, p.ecu)
    assert [rx.check(bytes(f.data)) for f in p.received()] == [why] * 20


def test_stale_counter(pair):
    p = pair(["stale:VEH_Pedals@0.05"])
    p.send(t=0.0)
    for k in range(5):
        p.send(t=0.1 + k * 0.01)
    got = p.received()
    assert [PEDALS.counter(bytes(m.data)) for m in got] == [0] * 6
    assert all(PEDALS.check(bytes(m.data)) is None for m in got)  # a stuck sender: CRC fine, counter not


def test_a_stale_authenticated_sender_repeats_its_freshness_value(pair):
    p = pair(["stale:VEH_Pedals@0.05"])
    p.send(t=0.0)
    for k in range(5):
        p.send({"accel_pedal_pct": 31.0 + k, "brake_pedal_pct": 0.0}, t=0.1 + k * 0.01)
    rx = E2EReceiver(PEDALS, p.ecu)
    assert [rx.check(bytes(m.data)) for m in p.received()] == [None] + ["stale"] * 5


def test_delay_holds_frames_until_their_time(pair):
    p = pair(["delay:VEH_Pedals@0-1,ms=50"])
    p.send(t=0.0)
    assert p.received() == []
    p.send(values=None, t=0.06, name="VEH_Dynamics")  # any later send releases what is due
    ids = [m.arbitration_id for m in p.received()]
    assert ids == [PEDALS.frame_id, CODEC["VEH_Dynamics"].frame_id]


@pytest.mark.parametrize("spec, expect", [
    ("freeze:accel_pedal_pct", [30.0, 30.0, 30.0]),
    ("freeze:accel_pedal_pct,value=12.5", [12.5, 12.5, 12.5]),
    ("jump:accel_pedal_pct,delta=40", [70.0, 80.0, 90.0]),
])
def test_signal_faults_keep_valid_e2e(pair, spec, expect):
    p = pair([spec])
    for v in (30.0, 40.0, 50.0):
        p.send({"accel_pedal_pct": v, "brake_pedal_pct": 0.0})
    got = p.received()
    rx = E2EReceiver(PEDALS, p.ecu)
    assert [rx.check(bytes(m.data)) for m in got] == [None] * 3  # a stuck sensor, not a broken frame: signed again
    assert [PEDALS.decode(bytes(m.data))["accel_pedal_pct"] for m in got] == pytest.approx(expect)


def test_nan_is_the_signals_not_available_value(pair):
    p = pair(["nan:battery_voltage_v"])
    p.send({"battery_voltage_v": 300.0, "battery_current_a": 0.0, "battery_soc_pct": 50.0}, name="BMS_Status")
    (m,) = p.received()
    d = CODEC["BMS_Status"].decode(bytes(m.data))
    assert math.isnan(d["battery_voltage_v"]) and d["battery_soc_pct"] == pytest.approx(50.0)


def test_a_fault_on_what_the_other_node_sends_does_nothing_here(pair):
    p = pair(["drop:VEH_Pedals", "kill:ecu"], node="plant")
    assert [f.kind for f in p.tx.faults] == ["drop"]
    q = pair(["drop:VEH_Pedals", "kill:ecu"], node="ecu")
    assert [f.kind for f in q.tx.faults] == ["kill"]


def test_full_transmit_queue_is_retried_with_back_off_and_counted(pair):
    p = pair(["txfull:plant,fail=2"])
    m = can.Message(arbitration_id=PEDALS.frame_id, data=PEDALS.encode({}, 0), is_extended_id=False)
    with pytest.raises(can.CanOperationError) as e:
        p.tx.send(m)
    assert e.value.error_code == errno.ENOBUFS
    stats = SendStats()
    assert send_with_retry(p.tx, m, stats)   # one more failure, then it goes
    assert stats.retries == 1 and stats.dropped == 0
    assert len(p.received()) == 1


def test_a_queue_that_never_drains_gives_frames_up_without_blocking(pair):
    import time

    p = pair(["txfull:plant,fail=1000"])
    stats = SendStats()
    m = can.Message(arbitration_id=PEDALS.frame_id, data=PEDALS.encode({}, 0), is_extended_id=False)
    from dbc.bus.frames import BACKOFF_S

    t0 = time.perf_counter()
    results = [send_with_retry(p.tx, m, stats) for _ in range(12)]  # one tick of the plant's frames
    dt = time.perf_counter() - t0
    assert not any(results) and stats.dropped == 12
    # Only the first frame backs off (its retries); the other 11 get one try each: 13 tries in all,
    # not 12 x (1 + retries). The time, for the reader (a loaded machine stretches it): the first
    # frame's back-off, the rest at once.
    assert stats.retries == len(BACKOFF_S) and sum(stats.errors.values()) == len(BACKOFF_S) + 1 + 11, stats.errors
    assert dt < 12 * sum(BACKOFF_S), dt   # far less than every frame backing off


def test_bus_down_fails_sends_at_once_and_reports_once_on_receive(pair):
    p = pair(["busdown@1-2"])
    stats = SendStats()
    p.t = 1.5
    m = can.Message(arbitration_id=PEDALS.frame_id, data=PEDALS.encode({}, 0), is_extended_id=False)
    assert not send_with_retry(p.tx, m, stats)
    assert stats.retries == 0 and stats.errors == {f"CanOperationError({errno.ENETDOWN})": 1}
    errors = {}
    assert recv_or_none(p.tx, 0.0, errors) is None and recv_or_none(p.tx, 0.0, errors) is None
    assert errors == {f"CanOperationError({errno.ENETDOWN})": 1}
    p.t = 2.5
    p.send()
    assert len(p.received()) == 1


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SO_MEMINFO is Linux's")
def test_the_kernels_receive_queue_drops_are_counted():
    """What a starved node lost at its full receive queue (SO_MEMINFO's drop count): every
    datagram sent to a socket with the smallest queue and not read is counted, nothing more."""
    import socket
    import types

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1)  # the kernel's minimum: a few datagrams
        rx.bind(("127.0.0.1", 0))
        bus = types.SimpleNamespace(socket=rx)
        assert rx_queue_drops(bus) == 0
        for _ in range(200):
            tx.sendto(bytes(16), rx.getsockname())
        rx.setblocking(False)
        got = 0
        while True:
            try:
                rx.recv(64)
            except BlockingIOError:
                break
            got += 1
        assert 0 < got < 200 and rx_queue_drops(bus) == 200 - got
    finally:
        rx.close()
        tx.close()


def test_a_bus_without_a_socket_has_no_drop_count():
    with can.Bus(interface="virtual", channel="drops") as bus:
        assert rx_queue_drops(bus) is None


def test_noise_rate(pair):
    p = pair(["noise@0-1,rate=2000"])
    for k in range(51):
        p.send(t=k * 0.01)
    got = p.received()
    noise = [m for m in got if m.arbitration_id != PEDALS.frame_id or len(m.data) != PEDALS.length]
    assert p.tx.stats.noise == 1000 and len(got) == 1000 + 51
    assert len({m.arbitration_id for m in noise}) > 300 and {len(m.data) for m in noise} == set(range(9))


def test_silence_and_kill_in_one_process(pair):
    p = pair(["silence:plant@1-2"])
    p.send(t=1.5)
    p.send(t=2.5)
    assert len(p.received()) == 1
    q = pair(["kill:plant@1"])
    q.send(t=0.5)
    q.send(t=1.0)
    q.send(t=3.0)  # dead for good
    assert len(q.received()) == 1


def test_kill_takes_the_process_down(root):
    p = subprocess.run([sys.executable, "-m", "firmware_py", "-i", "virtual", "-c", "x", "--mode", "realtime",
                        "--duration", "5", "--fault", "kill:ecu@0.3", "--no-rt-priority"],
                       capture_output=True, text=True, timeout=60, cwd=root)
    assert p.returncode == -9, p.stderr
    assert "killed by an injected fault at 0.30 s" in p.stderr


def test_opener_run_rejects_a_bad_fault_in_one_line(opener):
    p = opener("run", "--embedded", "--cycle", "nedc", "--fault", "drop:NOPE", timeout=60)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "no message 'NOPE'" in p.stderr
    assert "Traceback" not in p.stderr
