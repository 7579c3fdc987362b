"""Counting the frames a log lacks from the counters of the frames it holds (vehicle_sim/bench/logs/losses.py),
and the lock-step gate's belief (vehicle_sim/node/recorder_gate.py): pure, no bus.

Each case is a sequence of frames a sender really sent, with frames taken out or copies and forgeries put in,
and the count is checked against how many were taken out."""

from __future__ import annotations

import os
import time

from dbc.codec import default_codec
from vehicle_sim.bench.logs.losses import MAX_GAP_TICKS_KEPT, CounterGaps
from vehicle_sim.node.recorder_gate import GateWriter, RecorderGate

CODEC = default_codec()
DYN = CODEC["VEH_Dynamics"]      # E2E, 10 ms, a 4-bit alive counter
PEDALS = CODEC["VEH_Pedals"]     # SecOC, 10 ms, the freshness value's low byte
TICK_NS = 10_000_000


def _e2e(k: int) -> bytes:
    return DYN.encode({"vehicle_speed_kph": 50.0}, k % 16)


def _fv(k: int) -> bytes:
    return bytes(4) + bytes((k & 0xFF,)) + bytes(3)


def _feed(frames, with_time: bool = True) -> CounterGaps:
    g = CounterGaps(CODEC)
    for fid, data, k in frames:
        g.see(fid, data, k, k * TICK_NS if with_time else None)
    g.finish()
    return g


def test_a_whole_sequence_has_no_gap_and_duplicates_are_none() -> None:
    frames = [(DYN.frame_id, _e2e(k), k) for k in range(200)]
    frames.insert(50, frames[49])   # a retried tick's answer: the same frame again
    assert _feed(frames).missing == 0


def test_frames_taken_out_are_counted_at_their_ticks() -> None:
    kept = [k for k in range(300) if not (100 <= k < 107) and k != 200]
    g = _feed([(DYN.frame_id, _e2e(k), k) for k in kept])
    assert g.missing == 8
    assert g.ticks == set(range(100, 107)) | {200}


def test_holes_of_a_whole_turn_of_the_counter_are_read_off_the_time() -> None:
    for hole in (15, 16, 17, 31, 32, 1099):   # 16 and 32 leave the 4-bit counter where it was
        kept = [k for k in range(2000) if not (500 <= k < 500 + hole)]
        assert _feed([(DYN.frame_id, _e2e(k), k) for k in kept]).missing == hole, hole
        # the freshness byte (256) too
        assert _feed([(PEDALS.frame_id, _fv(k), k) for k in kept]).missing == hole, hole


def test_a_copy_or_a_forgery_between_genuine_frames_is_no_gap() -> None:
    for bad in (_e2e(3), _e2e(90 + 8), _e2e(90 - 8), bytes(8)):   # old copies, a far counter, zeros
        frames = [(DYN.frame_id, _e2e(k), k) for k in range(200)]
        frames.insert(100, (DYN.frame_id, bad, 99))
        assert _feed(frames).missing == 0, bad.hex()
    # a flood of copies of an old frame between every two genuine ones
    frames = []
    for k in range(300):
        frames.append((DYN.frame_id, _e2e(k), k))
        frames.append((DYN.frame_id, _e2e(7), k))
    assert _feed(frames).missing == 0


def test_a_gap_just_before_the_end_counts() -> None:
    kept = list(range(100)) + [110]
    assert _feed([(DYN.frame_id, _e2e(k), k) for k in kept]).missing == 10


def test_a_claim_of_millions_of_ticks_costs_nothing_and_is_no_gap() -> None:
    # a crafted log: ticks and times that jump by millions between two frames of an id
    t0 = time.process_time()   # CPU, not wall (a second job beside this one)
    g = CounterGaps(CODEC)
    for i in range(2000):
        k = (i % 2) * 10_000_000 + i
        g.see(DYN.frame_id, _e2e(i * 5), k, k * TICK_NS)
    g.finish()
    assert time.process_time() - t0 < 2.0
    assert len(g.ticks) <= MAX_GAP_TICKS_KEPT
    assert g.missing <= 2000 * 15   # at most a counter's turn a frame: never the ticks' millions


def test_the_gate_believes_no_tick_the_plant_has_not_started() -> None:
    r, w = os.pipe()
    writer = GateWriter(w)
    gate = RecorderGate(r, window=4, stall_s=0.5)
    writer.confirm(0xFFFFFE)        # a forged EM_Ack of a far tick, taken in by the recorder
    gate.before_tick(5)             # ticks 0-4 started: at most tick 4 can be held
    assert gate.confirmed == 4
    t0 = time.monotonic()
    gate.before_tick(9)             # needs tick 5: nobody confirms it, the gate waits (then stalls)
    assert gate.waits == 1 and time.monotonic() - t0 >= 0.45 and gate.stalls == 1 and not gate.waiting
    writer.confirm(9)
    gate.before_tick(12)            # the recorder confirms again: the gate waits for it again
    assert gate.waiting and gate.confirmed == 9
    writer.close()
    os.close(r)
