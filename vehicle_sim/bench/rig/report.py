"""The rig's run report: the plant's report plus what the ECU and the recorder say of the run."""

from __future__ import annotations

import sys

from vehicle_sim.bench.logs.mcap_log import McapLog
from vehicle_sim.bench.rig.config import RigConfig


def say_recording_stopped(why: str) -> None:
    # At once, on stderr: a long run should not find out at its end that it went unrecorded.
    print(f"opener run: {why}; the ECU and the plant keep running", file=sys.stderr, flush=True)



def finish(rep: dict, mlog: McapLog, cfg: RigConfig, topology: str) -> dict:
    rep["log"] = str(mlog.path)
    rep["strategy"] = cfg.strategy
    rep["topology"] = topology
    # After a write error only what was flushed before it is in the file.
    rep["recorded_frames"] = mlog.flushed_frames if mlog.failed else mlog.frames
    if mlog.rx_errors:
        rep["recorder_rx_errors"] = dict(mlog.rx_errors)
    rep["recorded_states"] = mlog.flushed_states if mlog.failed else mlog.states
    rep["recorded_by_id"] = {hex(k): v for k, v in mlog.frames_by_id.items()}
    sent = rep.get("plant_tx_frames", 0) + rep.get("ecu_tx_frames", 0)
    if not mlog.failed and not cfg.fault_args and "ecu_tx_frames" in rep and rep["recorded_frames"] < sent:
        # Frames on the bus the recorder never saw (its receive queue overflowed): the log is incomplete.
        rep["recorder_missed_frames"] = sent - rep["recorded_frames"]
    if mlog.failed:
        rep["recording_error"] = mlog.failed
    return rep

