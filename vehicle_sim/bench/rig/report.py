"""The rig's run report: the plant's report plus what the ECU and the recorder say of the run."""

from __future__ import annotations

import sys

from dbc.bus.filters import passes_filters
from vehicle_sim.bench.logs.mcap_writer import McapLog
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
    user = (cfg.bus or {}).get("can_filters")
    if user:  # a user's --filter keeps frames from the recorder too: those are not missed, only not asked for
        sent = sum(n for key in ("plant_tx_by_id", "ecu_tx_by_id") for fid, n in (rep.get(key) or {}).items()
                   if passes_filters(int(fid, 16), user))
    if not mlog.failed and not cfg.fault_args and "ecu_tx_frames" in rep and rep["recorded_frames"] < sent:
        # Frames on the bus the recorder never saw (its receive queue overflowed): the log is incomplete.
        rep["recorder_missed_frames"] = sent - rep["recorded_frames"]
    if mlog.failed:
        rep["recording_error"] = mlog.failed
    # Per node: what each sent and the log does not hold (a third node's frames are the recorder's alone to see).
    by_node = {}
    for node, key in (("plant", "plant_tx_by_id"), ("ecu", "ecu_tx_by_id")):
        sent_by_id = rep.get(key) or {}
        if sent_by_id:
            by_node[node] = sum(max(0, n - rep["recorded_by_id"].get(fid, 0)) for fid, n in sent_by_id.items()
                                if passes_filters(int(fid, 16), user))
    if by_node and not mlog.failed:
        rep["recorder_missing_by_node"] = by_node
    loss = mlog.losses
    # A run with faults drops and forges frames on purpose: its counter gaps are the faults' doing.
    if loss["kernel_drops"] or (loss["counter_gap_frames"] and not cfg.fault_args):
        # Seen by the recorder itself: kernel drops at its queue, gaps in the counters of what it holds
        # (a node's injected faults leave such gaps too; the log's metadata names the faults).
        rep["recorder_losses"] = {k: loss[k] for k in ("kernel_drops", "counter_gap_frames", "gap_ticks",
                                                        "gap_tick_ranges", "counter_gaps_by_message")}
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
