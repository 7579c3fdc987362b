"""Every key file made by the tools has an XCP key (seed & key), and the embedded rig's slave uses the
--keys file's, not the development one."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from dbc.bus.keys import load_keys
from firmware_py.core.calibration import load_calibration
from firmware_py.core.energy_manager import EnergyManager
from firmware_py.xcp.protocol import unlock_key

ROOT = Path(__file__).resolve().parents[2]


def _new(tmp: Path, name: str) -> Path:
    f = tmp / f"{name}.toml"
    p = subprocess.run([sys.executable, "-m", "vehicle_sim.commands", "keys", "new", str(f)], capture_output=True,
                       text=True, cwd=ROOT, timeout=60)
    assert p.returncode == 0, p.stderr
    assert "XCP" in p.stdout
    return f


def test_opener_keys_new_writes_an_xcp_key(tmp_path):
    dev = load_keys().keys["XCP"]
    got = [load_keys(_new(tmp_path, name), virtual=False).keys for name in ("one", "two")]
    for keys in got:
        assert len(keys["XCP"]) == 16 and keys["XCP"] != dev
        assert len(keys) >= 3                      # the senders' SecOC keys beside it
    assert got[0]["XCP"] != got[1]["XCP"]          # fresh each time


def test_the_embedded_rigs_slave_takes_the_keys_files_xcp_key(tmp_path):
    from vehicle_sim.bench.rig.config import RigConfig
    from vehicle_sim.bench.rig.embedded import _xcp_slave

    f = _new(tmp_path, "opener")
    k = load_keys(f, virtual=True).keys["XCP"]
    em = EnergyManager(load_calibration(), "BM13")
    for keys, want in ((f, k), (None, load_keys().keys["XCP"])):
        cfg = RigConfig(["--cycle", "nedc"], [], [], "BM13", xcp=True, keys=keys)
        x = _xcp_slave(em, cfg, {"interface": "virtual", "channel": "x"}, lambda s: None)
        assert x.command(b"\xff\x00")[0][0] == 0xFF
        (r,) = x.command(bytes((0xF8, 0, 0x01)))
        seed = r[2:]
        while len(seed) < 16:
            seed += x.command(bytes((0xF8, 1, 0x01)))[0][2:]
        key = unlock_key(bytes(seed[:16]), want)
        answers = [x.command(bytes((0xF7, 16 - i)) + key[i:i + 6])[0] for i in range(0, 16, 6)]
        assert answers[-1][0] == 0xFF and not x.locked & 0x01, (keys, answers)
    assert not x.fd and x.max_dto == 8
    fd = _xcp_slave(em, RigConfig([], [], [], "BM13", xcp=True), {"interface": "virtual", "channel": "x", "fd": True},
                    lambda s: None)
    assert fd.fd and fd.max_dto == 64
