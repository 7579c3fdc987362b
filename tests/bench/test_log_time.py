"""The recorder's clocks: simulated time on lock-step logs, receive time on real-time logs, and what
a log says about itself (value-table names, schemas, foxglove.Log events, the bus, its provenance).

A recorder is fed a lock-step conversation frame by frame, as it would receive it from the bus, with
receive times that have nothing to do with the ticks (a machine that runs 7x real time, stalls, and
retries a tick); the log must tell the ticks' time and keep the receive time beside it."""

from __future__ import annotations

import orjson
import pytest

from dbc.codec import default_codec
from dbc.lockstep import FLAG_RETRY, FLAG_STOP, HELLO_TICK, ack_data, sync_data
from vehicle_sim.bench.logs.mcap_reader import ReadReport, iter_frames, iter_messages
from vehicle_sim.bench.logs.mcap_schema import EVENT_TOPIC, RAW_TOPIC, STATE_TOPIC, event_text
from vehicle_sim.bench.logs.mcap_writer import MAX_PENDING_FRAMES, RAW_LAYOUTS, TICK_NS, WINDOW_NS, McapLog

CODEC = default_codec()
SYNC, ACK = CODEC["SIM_Sync"].frame_id, CODEC["EM_Ack"].frame_id
INV_F, TQ = CODEC["INV_F_Status"], CODEC["EM_TorqueCmd"]
STATUS = CODEC["EM_Status"]


def _conversation() -> list[tuple[int, int, bytes, int | None]]:
    """(receive time ns, id, data, the tick the frame belongs to): HELLO, ticks 0..2 with a retry of
    tick 1 after a 3 s stall, a STOP on tick 3. Receive times advance 1.4 ms a tick (7x real time)."""
    t = 1_900_000_000_123_456_789
    out = []

    def add(fid, data, tick, dt=200_000):
        nonlocal t
        t += dt
        out.append((t, fid, data, tick))

    add(SYNC, sync_data(CODEC, HELLO_TICK), None)
    add(ACK, ack_data(CODEC, HELLO_TICK, 0), None)
    for k in range(3):
        add(INV_F.frame_id, INV_F.encode({"front_speed_rpm": 100.0 * k}, k), k)
        if k == 1:  # the ack of tick 1 does not come: a stall, the plant sends the tick again
            add(SYNC, sync_data(CODEC, k), k)
            add(INV_F.frame_id, INV_F.encode({"front_speed_rpm": 100.0 * k}, k), k, dt=3_000_000_000)
            add(SYNC, sync_data(CODEC, k, FLAG_RETRY), k)
        else:
            add(SYNC, sync_data(CODEC, k), k)
        add(TQ.frame_id, TQ.encode({"torque_cmd_rear_nm": 10.0 * k}, k), k)
        add(ACK, ack_data(CODEC, k, 1), k)
    add(INV_F.frame_id, INV_F.encode({"front_speed_rpm": 300.0}, 3), 3)
    add(SYNC, sync_data(CODEC, 3, FLAG_STOP), 3)
    return out


def _record(path, frames, tick_time=True, states=(), layout="tick"):
    log = McapLog(path, CODEC, tick_time=tick_time, bus_name="vcan0", raw_layout=layout)
    for t, fid, data, _ in frames:
        log.frame(t, fid, data)
    for tick in states:
        log.state(frames[-1][0], {"tick": tick, "ecu_mode": 1})
    log.event("plant", line="commands timed out at tick 2")
    log.close()
    assert log.failed is None
    return log


@pytest.mark.parametrize("layout", RAW_LAYOUTS)
def test_a_lock_step_log_tells_simulated_time_and_keeps_the_receive_time(tmp_path, layout):
    frames = _conversation()
    _record(tmp_path / "ls.mcap", frames, states=(0, 1, 2), layout=layout)
    got = list(iter_frames(tmp_path / "ls.mcap"))
    received = list(iter_frames(tmp_path / "ls.mcap", publish_time=True))
    # Every frame once, in the order received (the plant's frames wait for their sync, and keep their order).
    assert [(fid, data) for _, fid, data, _ in got] == [(fid, data) for _, fid, data, _ in frames]
    t0 = got[0][0]
    assert t0 % 1_000_000 == 0  # the run's start epoch, in whole ms
    for (t, fid, _, _), (_, _, _, tick) in zip(got, frames):
        want = t0 if tick is None else t0 + tick * TICK_NS
        assert t == want, (hex(fid), tick, (t - t0) / 1e6)
    assert [t for t, *_ in received] == [t for t, *_ in frames]  # publish_time: the receive time, untouched
    # The span is the driven time (3 ticks), not the 3 s stall nor the receive times' 7x.
    assert got[-1][0] - t0 == 3 * TICK_NS
    # The ECU's state after step k at tick k's time; events at the time they came.
    states = [(t, orjson.loads(d)["tick"]) for _, t, d in iter_messages(tmp_path / "ls.mcap", {STATE_TOPIC})]
    assert states == [(t0 + k * TICK_NS, k) for k in (0, 1, 2)]
    # The raw frame's stamp is the log time, its frame_id the bus channel.
    raw = [orjson.loads(d) for _, _, d in iter_messages(tmp_path / "ls.mcap", {RAW_TOPIC})]
    assert len(raw) == (len(frames) if layout == "frame" else 4)   # format 2: a message a tick, 0 (with the HELLO) to 3
    assert raw[-1]["header"] == {"stamp": {"sec": got[-1][0] // 10**9, "nsec": got[-1][0] % 10**9}, "frame_id": "vcan0"}


@pytest.mark.parametrize("layout", RAW_LAYOUTS)
def test_a_real_time_log_keeps_the_receive_time(tmp_path, layout):
    frames = _conversation()
    _record(tmp_path / "rt.mcap", frames, tick_time=False, layout=layout)
    assert [t for t, *_ in iter_frames(tmp_path / "rt.mcap")] == [t for t, *_ in frames]
    assert [t for t, *_ in iter_frames(tmp_path / "rt.mcap", publish_time=True)] == [t for t, *_ in frames]
    if layout == "tick":   # one message a 10 ms window of receive time, at its first frame's time
        windows = sorted({t // WINDOW_NS for t, *_ in frames})
        msgs = [(t, orjson.loads(d)) for _, t, d in iter_messages(tmp_path / "rt.mcap", {RAW_TOPIC})]
        assert [t // WINDOW_NS for t, _ in msgs] == windows and not any(m["tick_time"] for _, m in msgs)


def test_a_new_run_in_the_same_log_starts_after_the_last(tmp_path):
    """A second HELLO (the plant restarted) begins at tick 0 again: its time must not go back."""
    frames = _conversation()
    _record(tmp_path / "two.mcap", frames + [(t + 10**10, fid, d, k) for t, fid, d, k in frames])
    times = [t for t, *_ in iter_frames(tmp_path / "two.mcap")]
    assert times == sorted(times) and times[len(frames)] > times[len(frames) - 1]


def test_a_flood_without_syncs_is_written_not_held(tmp_path):
    """A node that floods the bus and never syncs: the recorder holds at most MAX_PENDING_FRAMES of it."""
    log = McapLog(tmp_path / "flood.mcap", CODEC, tick_time=True)
    t = 10**18
    worst = 0
    for i in range(3 * MAX_PENDING_FRAMES + 5):
        log._on_frame(t + i, 0x5A5, bytes([i & 0xFF]))  # on the writer's own path, to watch what it holds
        worst = max(worst, len(log._pending))
    log.close()
    assert worst < MAX_PENDING_FRAMES
    assert sum(1 for _ in iter_frames(tmp_path / "flood.mcap")) == 3 * MAX_PENDING_FRAMES + 5


def test_decoded_channels_carry_value_table_names_and_events_are_foxglove_logs(tmp_path):
    log = McapLog(tmp_path / "named.mcap", CODEC, tick_time=True)
    log.frame(10**18, STATUS.frame_id, STATUS.encode({"ecu_mode": 2, "split_mode": 1, "u_f": 0.25}, 0))
    log.event("plant", line="traction off: commands timed out")
    log.event("run-stopped", error="the ECU went away")
    log.close()
    (status,) = [orjson.loads(d) for _, _, d in iter_messages(tmp_path / "named.mcap", {"/can/EM_Status"})]
    assert status["ecu_mode"] == "degraded" and status["ecu_mode_value"] == 2
    assert status["split_mode"] == "two_motors" and status["split_mode_value"] == 1
    assert status["u_f"] == pytest.approx(0.25, abs=0.01) and status["e2e_ok"] is True
    events = [orjson.loads(d) for _, _, d in iter_messages(tmp_path / "named.mcap", {EVENT_TOPIC})]
    assert [(e["name"], e["level"], e["message"]) for e in events] == [
        ("plant", 2, "traction off: commands timed out"), ("rig", 4, "run-stopped error=the ECU went away")]
    assert all(set(e["timestamp"]) == {"sec", "nsec"} for e in events)
    # An older log's event ({"event": ..., "line": ...}) still reads as text.
    assert event_text({"event": "plant", "line": "old"}) == "old" and event_text(events[0]) == events[0]["message"]


def test_frames_the_recorder_held_are_written_at_close(tmp_path):
    """A run cut off after the plant's frames and before their sync: the frames are still in the log."""
    log = McapLog(tmp_path / "cut.mcap", CODEC, tick_time=True)
    log.frame(1, SYNC, sync_data(CODEC, 0))
    log.frame(2, INV_F.frame_id, INV_F.encode({}, 1))
    log.close()
    rr = ReadReport()
    got = list(iter_frames(tmp_path / "cut.mcap", rr))
    assert [fid for _, fid, _, _ in got] == [SYNC, INV_F.frame_id] and not rr.truncated
    (msg,) = [orjson.loads(d) for _, _, d in iter_messages(tmp_path / "cut.mcap", {RAW_TOPIC})]
    assert [f["id"] for f in msg["frames"]] == [SYNC, INV_F.frame_id]
