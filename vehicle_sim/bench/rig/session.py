"""`opener run`: the energy manager, the plant and the recorder, on one bus.

On a real bus (vcan0, or whatever was named) the ECU and the plant are two
separate processes (``python -m firmware_py`` and ``python -m vehicle_sim``)
and this process records every frame to MCAP, with the ECU's internal state
arriving as JSON lines on the ECU's stdout. Where no vcan0 exists and no bus
was named, or the bus named is python-can's virtual one (it reaches no other
process), all three run in this process, as threads on python-can's
in-process ``virtual`` bus - still through the encoded frames, the protocol
and the recorder.
"""

from __future__ import annotations

import threading
from typing import Any

from dbc.bus.options import is_virtual
from vehicle_sim.bench.rig.config import RigConfig
from vehicle_sim.bench.rig.embedded import run_embedded
from vehicle_sim.bench.rig.two_process import run_two_process


def run(cfg: RigConfig, stop: threading.Event, log=print, on_progress=None) -> dict[str, Any]:
    """One run of the rig: embedded when ``cfg.bus`` is None (a virtual bus of its own) or python-can's
    virtual bus (that one: it reaches no other process), else two processes on it.
    ``on_progress(t_sim_s)``: the simulated seconds driven, about ten times a second (bench.rig.progress)."""
    if cfg.bus is None or is_virtual(cfg.bus):
        return run_embedded(cfg, stop, log, on_progress)
    return run_two_process(cfg, stop, log, on_progress)
