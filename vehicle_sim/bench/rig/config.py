"""The rig's configuration: what one run of ECU + plant + recorder on a bus is given, and where its log goes."""

from __future__ import annotations

import hashlib
import itertools
import os
import secrets
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

import vehicle_sim
from dbc import DBC_PATH, load_database
from dbc.codec import Codec, default_codec
from dbc.common.errors import EXIT_FAILED, OpenerError

# Where the logs go unless a command is told: $OPENER_LOG_DIR, else logs/ in the working
# directory - never the package's own folder, which for an installed package is in
# site-packages. (Run from a clone's root, that is the clone's logs/, the README's example.)
LOG_DIR_ENV = "OPENER_LOG_DIR"
LOG_DIR_RULE = f"${LOG_DIR_ENV}, else ./logs"


def log_dir() -> Path:
    """The logs' folder by the rule above, read when a run starts (not at import); absolute, so
    the path a report or ``--json`` names holds from any folder its reader stands in."""
    return Path(os.environ.get(LOG_DIR_ENV) or "logs").absolute()



def recorder_keys(cfg: RigConfig, codec: Codec, bus_cfg: dict | None):
    """The keys the recorder verifies the run's authenticated frames with (the nodes' keys), or None
    for a matrix without authentication, or where the keys do not load - the nodes then say why in
    their one line, and the recorder believes the frames on the matrix's own check."""
    if not codec.secured:
        return None
    from dbc.bus.keys import keys_for_bus
    from dbc.secoc import KeyFileError

    try:
        return keys_for_bus(cfg.keys, bus_cfg)
    except (KeyFileError, OSError):
        return None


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
    bus: dict | None = None        # the resolved bus config (dbc.bus.options.configured); None: embedded on a virtual bus of its own
    log_path: Path | None = None
    ack_timeout: float = 2.0
    quiet: bool = False
    fault_args: list[str] = field(default_factory=list)   # --fault SPEC ... / --scenario FILE, for both nodes
    dbc: Path | None = None        # None: the shipped dbc/opener.dbc
    metadata: dict = field(default_factory=dict)  # more for the log's "opener" record (e.g. course, run, seed)
    overwrite: bool = False        # replace an existing log file (else the run refuses it)
    live: tuple[str, int] | None = None  # (host, port): serve the log's channels live (Foxglove WebSocket)
    keys: Path | None = None       # SecOC key file of both nodes (None: the development keys, virtual buses only)
    xcp: bool = False              # the ECU answers an XCP master (firmware_py.xcp.slave); its writes go to /xcp/calibration

    def codec(self):
        if self.dbc is None:
            return default_codec()

        return Codec(load_database(self.dbc))

    @property
    def dbc_args(self) -> list[str]:
        return (["--dbc", str(self.dbc)] if self.dbc is not None else []) + (
            ["--keys", str(self.keys)] if self.keys is not None else [])



# The calibration files a run reads, by their option (the ECU's defaults where not given).
_CAL_OPTIONS = (("--ecu-calibration", "ecu_calibration"), ("--motor-map", "motor_map"), ("--predictor", "predictor"))
MEDIA_TYPES = {".dbc": "text/x-dbc", ".toml": "application/toml", ".npz": "application/x-npz"}


def log_provenance(cfg: RigConfig) -> tuple[dict[str, str], list[tuple[str, bytes, str]]]:
    """What a log carries so that it says how it was made: metadata (project version, the
    SHA-256 of the DBC and of each calibration file, what was driven, strategy, mode) and
    the files themselves as attachments (name, data, media type)."""
    from firmware_py.core.calibration import DEFAULT_ECU
    from firmware_py.core.motor_map import DEFAULT_MAP
    from firmware_py.core.predictor import DEFAULT_PATH as DEFAULT_PREDICTOR

    given = {cfg.cal_args[i]: cfg.cal_args[i + 1] for i in range(0, len(cfg.cal_args) - 1, 2)}
    defaults = {"--ecu-calibration": DEFAULT_ECU, "--motor-map": DEFAULT_MAP, "--predictor": DEFAULT_PREDICTOR}
    files = [("dbc", Path(cfg.dbc) if cfg.dbc is not None else DBC_PATH)]
    for opt, role in _CAL_OPTIONS:
        path = Path(given[opt]) if opt in given else defaults[opt]
        if opt in given or path.exists():  # the predictor's weights are optional
            files.append((role, path))
    meta = {"version": vehicle_sim.__version__, "strategy": cfg.strategy, "mode": cfg.mode,
            "time": "simulated (start + tick x 10 ms; publish_time: receive time)" if cfg.mode == "lockstep"
            else "bus receive time", "driven": " ".join(cfg.cycle_args) or "(default cycle)",
            # Which keys, never the keys (nor a hash of them: an offline guess would check against it).
            "secoc_keys": f"key file {cfg.keys.name}" if cfg.keys is not None else "development (dbc/dev_keys.toml)"}
    if cfg.xcp:
        meta["xcp"] = "on: calibration changes in /xcp/calibration"
    attachments = []
    for role, path in files:
        try:
            data = path.read_bytes()  # read and checked by the nodes already; small (the largest is 0.2 MB)
        except OSError:
            continue
        meta[f"{role}_file"] = path.name
        meta[f"{role}_sha256"] = hashlib.sha256(data).hexdigest()
        attachments.append((f"{role}/{path.name}", data, MEDIA_TYPES.get(path.suffix, "application/octet-stream")))
    return meta, attachments


_RUNS = itertools.count()  # this process's runs: no two of them share a stamp


def run_stamp() -> str:
    """The time, the process id, this process's run number and a random token: two runs
    started in the same second never share a default log name - in one process by the
    number, in two by the pid (a pid reused within the second: the token, 1 in 65536)."""
    return f"{datetime.now().strftime('%Y%m%d-%H%M%S')}-{os.getpid()}-{next(_RUNS)}{secrets.token_hex(2)}"


def default_log_path(cycle: str, strategy: str, mode: str) -> Path:
    return log_dir() / f"{run_stamp()}_{cycle}_{strategy}_{mode}.mcap"

