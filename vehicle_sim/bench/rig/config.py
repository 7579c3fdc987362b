"""The rig's configuration: what one run of ECU + plant + recorder on a bus is given, and where its log goes."""

from __future__ import annotations

import os
import secrets
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

from dbc import load_database
from dbc.codec import Codec, default_codec
from dbc.errors import EXIT_FAILED, OpenerError

ROOT = Path(__file__).resolve().parents[3]

LOG_DIR = ROOT / "logs"



class RigError(OpenerError, RuntimeError):
    """The rig could not run; the message is one line."""

    code = EXIT_FAILED  # the run could not go on



@dataclass
class RigConfig:
    cycle_args: list[str]          # --cycle X / --cycle-file F, --duration S
    plant_args: list[str]          # --sync/--no-sync, --hold-temperatures, ...
    cal_args: list[str]            # --ecu-calibration, --motor-map, --predictor
    strategy: str
    mode: str = "lockstep"
    bus: dict | None = None        # None: embedded virtual bus
    log_path: Path | None = None
    ack_timeout: float = 2.0
    quiet: bool = False
    fault_args: list[str] = field(default_factory=list)   # --fault SPEC ... / --scenario FILE, for both nodes
    dbc: Path | None = None        # None: the shipped dbc/opener.dbc
    metadata: dict = field(default_factory=dict)  # more for the log's "opener" record (e.g. course, run, seed)
    overwrite: bool = False        # replace an existing log file (else the run refuses it)

    def codec(self):
        if self.dbc is None:
            return default_codec()

        return Codec(load_database(self.dbc))

    @property
    def dbc_args(self) -> list[str]:
        return ["--dbc", str(self.dbc)] if self.dbc is not None else []



def run_stamp() -> str:
    """The time, the process id and a short random token: two runs started in the same
    second (by two processes, or one) never share a default log name."""
    return f"{datetime.now().strftime('%Y%m%d-%H%M%S')}-{os.getpid()}-{secrets.token_hex(2)}"


def default_log_path(cycle: str, strategy: str, mode: str) -> Path:
    return LOG_DIR / f"{run_stamp()}_{cycle}_{strategy}_{mode}.mcap"

