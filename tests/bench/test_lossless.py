"""Every frame, every time: two-process runs over udp_multicast (a private network namespace),
the recorder loaded or starved on purpose, every frame counted.

A lost frame is a correctness result, not a timing one: in lock-step the log holds every frame
every node sent, under load and with the recorder stopped outright (the plant waits for it:
vehicle_sim/node/recorder_gate.py), and replays identical. Real time cannot wait: a starved
recorder loses frames, and then the report, /rig/events, the log's metadata and the replay
all say so."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from dbc.codec import default_codec
from tests.netns import NETNS, NETNS_WHY, netns_ok
from vehicle_sim.bench.logs.mcap_reader import iter_messages, read_metadata
from vehicle_sim.bench.logs.mcap_schema import EVENT_TOPIC, RECORDING_METADATA

pytestmark = [pytest.mark.slow, pytest.mark.skipif(not sys.platform.startswith("linux") or not netns_ok(), reason=NETNS_WHY)]


def _drive(root: Path, out: Path, *args: str) -> dict:
    p = subprocess.run(["unshare", "-n", "sh", "-c", NETNS, "sh", sys.executable, "-m", "tests.bench.lossless_drive",
                        str(out), *args], capture_output=True, text=True, timeout=900, cwd=root)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


def _every_frame_recorded(got: dict) -> None:
    rep = got["report"]
    assert got["rc"] == 0, got["err"]
    rec = rep["recorded_by_id"]
    for key in ("plant_tx_by_id", "ecu_tx_by_id"):
        sent = {fid: n for fid, n in rep[key].items() if n}
        assert sent, key
        assert {fid: rec.get(fid, 0) for fid in sent} == sent, key
    assert "recorder_losses" not in rep and "recorder_missed_frames" not in rep, rep
    assert rep["recorder_missing_by_node"] == {"plant": 0, "ecu": 0}
    assert got["replay_rc"] == 0 and "result: identical" in got["replay_out"], got["replay_out"]


def test_lockstep_records_every_frame_with_busy_loops_and_a_third_node(root: Path, tmp_path: Path) -> None:
    # three busy loops on two CPUs, and a third node (XCP commands at 300 Hz, the ECU answering)
    got = _drive(root, tmp_path, "--duration", "20", "--busy", "3", "--third-node", "300")
    _every_frame_recorded(got)
    rep = got["report"]
    xcp = hex(default_codec()["XCP_Cmd"].frame_id)
    assert got["third_sent"] > 100 and rep["recorded_by_id"][xcp] == got["third_sent"]


def test_lockstep_waits_for_a_recorder_that_is_stopped(root: Path, tmp_path: Path) -> None:
    # The recorder's process stopped for 4 s: without the gate the nodes drive on and its
    # receive queue overflows; with it the plant waits, and nothing is lost.
    # (stopped 4 s after the start: a loaded machine takes seconds to start both nodes, and a stop
    # before the drive begins has nothing to hold up)
    got = _drive(root, tmp_path, "--duration", "40", "--stop-at", "4", "--stop-for", "4")
    _every_frame_recorded(got)
    gate = got["report"]["recorder_gate"]
    assert gate["waits"] > 0 and gate["waited_s"] > 2.0 and gate["open"], gate


def test_forged_syncs_acks_and_copies_neither_open_the_gate_nor_count_as_losses(root: Path, tmp_path: Path) -> None:
    # a node without keys: a forged SIM_Sync and EM_Ack of a far tick, copies of an old frame; then the
    # recorder stopped for 4 s: the plant still waits for it, and the log lacks nothing
    got = _drive(root, tmp_path, "--duration", "40", "--forge", "--stop-at", "4", "--stop-for", "4")   # (as above)
    rep = got["report"]
    assert got["rc"] == 0, got["err"]
    sent = {fid: n for fid, n in rep["plant_tx_by_id"].items() if n} | {fid: n for fid, n in rep["ecu_tx_by_id"].items() if n}
    assert all(rep["recorded_by_id"].get(fid, 0) >= n for fid, n in sent.items()), rep
    assert "recorder_losses" not in rep, rep["recorder_losses"]
    gate = rep["recorder_gate"]
    assert gate["waits"] > 0 and gate["waited_s"] > 2.0 and gate["confirmed"] < 0xFFFFFE, gate
    assert not got["replay_out"].startswith("INCOMPLETE"), got["replay_out"]


def test_a_starved_real_time_recorder_counts_what_it_lost(root: Path, tmp_path: Path) -> None:
    # Real time: the recorder stopped for 14 s, longer than its receive queue lasts at ~1000 frames/s.
    got = _drive(root, tmp_path, "--mode", "realtime", "--duration", "25", "--stop-at", "4", "--stop-for", "14")
    rep = got["report"]
    loss = rep.get("recorder_losses")
    assert loss and loss["kernel_drops"] > 100 and loss["counter_gap_frames"] > 100, (rep, got["err"])
    assert rep["recorder_missed_frames"] == loss["kernel_drops"]   # the kernel's count is the exact one
    # the report's counted gaps are within a few frames of the kernel's (frames without counters aside)
    assert 0.9 * loss["kernel_drops"] <= loss["counter_gap_frames"] <= loss["kernel_drops"]
    log = Path(got["log"])
    events = [json.loads(d) for _, _, d in iter_messages(log, {EVENT_TOPIC})]
    lost = [e for e in events if e.get("event") == "frames-lost"]
    assert lost and lost[-1]["total_kernel_drops"] == loss["kernel_drops"]
    meta = read_metadata(log, RECORDING_METADATA)
    assert int(meta["kernel_drops"]) == loss["kernel_drops"] and int(meta["gap_ticks"]) > 10
    first, *rest = got["replay_out"].splitlines()
    assert got["replay_rc"] == 1 and first.startswith("INCOMPLETE LOG: "), got["replay_out"]
    assert f"{loss['kernel_drops']} frames dropped at the recorder's receive queue" in first
    assert any(line.strip().startswith("result: INCOMPLETE LOG (") for line in rest)
    # analyze says it first too
    a = subprocess.run([sys.executable, "-m", "vehicle_sim.commands", "analyze", str(log), "--no-plots", "--out",
                        str(tmp_path / "an")], capture_output=True, text=True, timeout=300, cwd=root)
    assert a.returncode == 0 and a.stdout.startswith("INCOMPLETE LOG: "), (a.stdout, a.stderr)
