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



def node_rejections(ecu: dict, plant: dict) -> dict:
    """What each node refused in a run, per message and reason, for the log's "rejected" event:
    with the attacker's "attack-report" the bench measures an attack from the log alone.
    ``ecu``: the ECU's summary (firmware_py's ``_summary``: rejected, foreign, rejected_sync,
    secoc); ``plant``: the plant's report (vehicle_sim.node.main.report_dict)."""
    ecu_by_msg = {m: dict(c) for m, c in (ecu.get("rejected") or {}).items()}
    # The ECU's input supervision counts every input message; SIM_Sync, the tick, is verified
    # before it (its SecOC counts it), so it is taken from there.
    sync = (((ecu.get("secoc") or {}).get("rejected") or {}).get("SIM_Sync"))
    if sync:
        ecu_by_msg["SIM_Sync"] = dict(sync)
    plant_by_msg = {}
    if plant.get("command_rejects"):
        plant_by_msg["EM_TorqueCmd"] = dict(plant["command_rejects"])
    if plant.get("status_rejects"):
        plant_by_msg["EM_Status"] = dict(plant["status_rejects"])
    return {"ecu": ecu_by_msg, "plant": plant_by_msg,
            "ecu_foreign": ecu.get("foreign", 0), "ecu_rejected_sync": ecu.get("rejected_sync", 0),
            "plant_foreign": plant.get("plant_foreign_frames", 0), "plant_foreign_syncs": plant.get("foreign_syncs", 0)}
