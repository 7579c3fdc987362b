"""Calibrating the running rig with pyxcp (scripts/xcp_session.py, a real XCP master from PyPI).

BM13 drives the first 120 s of the NEDC. Once the ECU has stepped tick 3000, the
session writes α = 20 Nm, β = 5 Nm (thesis eq. 3.6/3.7; the file says 40/10)
through the working page while the ECU runs on the reference page, so both take
effect in one step. Then:

* the DAQ list (tick, u_f and both torque commands on the 10 ms event) says
  what the log's /ecu/state says at every tick it sampled;
* /xcp/calibration holds the two changes, at one tick K >= 3000;
* the mode switches before K are those of an offline run with 40/10 throughout,
  and those after K those of an offline run with 20/5 from the start;
* the lock-step replay of the log (which applies /xcp/calibration at K) is byte
  for byte the recorded ECU (embedded rig: the virtual bus loses nothing).

Embedded (one process, python-can's virtual bus, the master in the rig's process)
and two processes over udp_multicast in a private network namespace. The guest's
vcan0 run is in tests/bench/test_vcan.py."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import orjson
import pytest

from tests.netns import NETNS, NETNS_WHY, netns_ok

pytest.importorskip("pyxcp")
pytest.importorskip("pya2l")

ROOT = Path(__file__).resolve().parents[2]
DURATION_S = 120.0
AT_TICK = 3000
SETS = ("BM13.alpha_nm=20", "BM13.beta_nm=5")


def _session_module():
    spec = importlib.util.spec_from_file_location("xcp_session", ROOT / "scripts" / "xcp_session.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _session_args(a2l: Path, out: Path, bus: list[str]) -> list[str]:
    args = [*bus, "--a2l", str(a2l), "--daq", "tick,u_f,torque_cmd_front_nm,torque_cmd_rear_nm", "--at-tick",
            str(AT_TICK), "--atomic", "--until-tick", "9000", "--json", str(out)]
    for s in SETS:
        args += ["--set", s]
    return args


@pytest.fixture(scope="module")
def a2l(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("a2l") / "em.a2l"
    subprocess.run([sys.executable, "-m", "vehicle_sim.commands", "a2l", "-o", str(p)], check=True, cwd=ROOT,
                   capture_output=True)
    return p


@pytest.fixture(scope="module")
def offline_switch_ticks() -> dict[str, list[int]]:
    """The ticks at which an offline BM13 changes mode, with 40/10 and with 20/5 from the start."""
    from firmware_py.core.calibration import load_calibration
    from vehicle_sim.bench.offline.ecu_adapter import ecu_factory
    from vehicle_sim.driving.cycles import get_cycle
    from vehicle_sim.loop.runner import run_offline
    from vehicle_sim.plant.model import PlantOptions
    from vehicle_sim.plant.parameters import load_params

    cal = load_calibration()
    d = cal.ecu.designs["BM13"]
    out = {}
    for key, alpha, beta in (("40/10", 40.0, 10.0), ("20/5", 20.0, 5.0)):
        c = replace(cal, ecu=replace(cal.ecu, designs={**cal.ecu.designs, "BM13": replace(d, alpha_nm=alpha, beta_nm=beta)}))
        r = run_offline(get_cycle("nedc").truncated(DURATION_S), ecu_factory(c, "BM13"), load_params(), PlantOptions())
        two = np.asarray(r.series["u_f"]) > 0.0           # row k: the command of tick k
        out[key] = (np.flatnonzero(two[1:] != two[:-1]) + 1).tolist()
    assert out["40/10"] != out["20/5"]   # the values matter on this stretch of the cycle
    return out


def _check_session(log: Path, session: dict, offline: dict[str, list[int]], a2l_epk: str) -> int:
    from vehicle_sim.bench.logs.mcap_reader import iter_messages

    assert session["id"] == a2l_epk and session["before"] == {"BM13.alpha_nm": 40.0, "BM13.beta_nm": 10.0}
    assert session["after"] == {"BM13.alpha_nm": 20.0, "BM13.beta_nm": 5.0}
    writes = [orjson.loads(d) for _, _, d in iter_messages(log, {"/xcp/calibration"})]
    assert [(w["symbol"], w["old"], w["new"]) for w in writes] == [("BM13.alpha_nm", 40.0, 20.0), ("BM13.beta_nm", 10.0, 5.0)]
    k = writes[0]["tick"]
    assert writes[1]["tick"] == k >= AT_TICK     # one step takes both (the page switch)
    states = {r["tick"]: r for r in (orjson.loads(d) for _, _, d in iter_messages(log, {"/ecu/state"}))}
    samples = session["samples"]
    assert len(samples) > 1500   # every 3rd step (the DAQ budget) from about tick 600 to 9000
    f32 = lambda v: float(np.float32(v))  # noqa: E731 - the DAQ list carries FLOAT32
    for s in samples:
        st = states[s["tick"]]
        assert (s["u_f"], s["torque_cmd_front_nm"], s["torque_cmd_rear_nm"]) == \
            (f32(st["u_f"]), f32(st["torque_cmd_front_nm"]), f32(st["torque_cmd_rear_nm"])), s
    two = [(t, states[t]["u_f"] > 0.0) for t in sorted(states)]
    switch_ticks = [t for (t, m), (_, m0) in zip(two[1:], two[:-1]) if m != m0]
    assert [t for t in switch_ticks if t < k] == [t for t in offline["40/10"] if t < k]
    assert [t for t in switch_ticks if t >= k] == [t for t in offline["20/5"] if t >= k]
    assert len([t for t in switch_ticks if t >= k]) >= 3
    return k


# The master and the embedded rig in one fresh interpreter of their own. Not in pytest's process: there,
# after an hour of other tests, pyxcp's threads got so little of the interpreter beside the rig's
# CPU-bound lock-step thread that its commands went out 2-3 s apart and an answer timed out (every run
# of the serial stage, never the file alone, 7 runs). What in the long-lived interpreter does it was not
# found; a rig of its own process is what a user runs.
EMBEDDED_SESSION = r"""
import json, sys, threading, time
sys.path.insert(0, sys.argv[1])
from pathlib import Path
from tests.bench.test_xcp_rig import DURATION_S, _session_args, _session_module
from vehicle_sim.bench.rig.config import RigConfig
from vehicle_sim.bench.rig.embedded import run_embedded

a2l, log, out, ready, res = (Path(a) for a in sys.argv[2:7])
ch = sys.argv[7]
session = _session_module()
rc = []
# --timeout 5: the ECU answers from the plant's thread, once a tick, sharing this interpreter with the
# master; on a loaded machine one answer took over pyxcp's default 1 s, and the retried GET_ID then
# read a stale answer's bytes (one CI run: a truncated EPK).
args = [*_session_args(a2l, out, ["-i", "virtual", "-c", ch]), "--ready", str(ready), "--timeout", "5"]
th = threading.Thread(target=lambda: rc.append(session.main(args)), daemon=True)
th.start()
# The master first, the rig once it is connecting (--ready): a lock-step drive does not wait for a
# master, and on a loaded machine could end before pyxcp and the A2L are loaded.
deadline = time.monotonic() + 120
while not ready.exists() and th.is_alive() and time.monotonic() < deadline:
    time.sleep(0.05)
if not ready.exists():
    sys.exit(f"the master never got to connecting: {rc}")
cfg = RigConfig(["--cycle", "nedc", "--duration", str(DURATION_S)], [], [], "BM13",
                bus={"interface": "virtual", "channel": ch}, log_path=log, xcp=True)
rep = run_embedded(cfg, threading.Event(), log=lambda s: None)
th.join(timeout=120)
res.write_text(json.dumps({"rc": rc, "switches": rep["switches"]}))
"""


def test_pyxcp_calibrates_the_embedded_rig_live_and_the_log_replays_byte_for_byte(tmp_path, a2l, offline_switch_ticks):
    from vehicle_sim.bench.logs.replay import replay_lockstep

    log, out, res = tmp_path / "xcp.mcap", tmp_path / "session.json", tmp_path / "result.json"
    p = subprocess.run([sys.executable, "-c", EMBEDDED_SESSION, str(ROOT), str(a2l), str(log), str(out),
                        str(tmp_path / "ready"), str(res), f"xcp-rig-{time.monotonic_ns()}"],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert p.returncode == 0 and res.exists(), (p.stdout[-2000:], p.stderr[-3000:])
    got = json.loads(res.read_text())
    assert got["rc"] == [0], (p.stdout[-3000:], p.stderr[-2000:])
    epk = _session_module().read_a2l(a2l)[0]
    k = _check_session(log, json.loads(out.read_text()), offline_switch_ticks, epk)
    cmp, info = replay_lockstep(log)
    assert cmp.ok and cmp.identical == cmp.compared > 2 * 10_000, (cmp.result, cmp.first, cmp.missing, cmp.left_out)
    assert info["calibration_writes"] == 2 and got["switches"] == len(
        [t for t in offline_switch_ticks["40/10"] if t < k]) + len([t for t in offline_switch_ticks["20/5"] if t >= k])


@pytest.mark.skipif(not netns_ok(), reason=NETNS_WHY)
def test_pyxcp_calibrates_the_two_process_rig_over_udp_multicast(tmp_path, a2l, offline_switch_ticks):
    """The ECU in its own process (python -m firmware_py --xcp), pyxcp in a third, on udp_multicast."""
    log, out = tmp_path / "xcp2.mcap", tmp_path / "session2.json"
    bus = ["-i", "udp_multicast", "-c", "239.74.163.2"]
    session = " ".join(_session_args(a2l, out, bus))
    # The master first, the rig once it is connecting (--ready): a lock-step drive does not wait for a
    # master, and on a loaded machine could end before pyxcp and the A2L are loaded.
    ready = tmp_path / "ready"
    script = (f"{sys.executable} {ROOT}/scripts/xcp_session.py {session} --ready {ready} & M=$!; "
              f"while [ ! -e {ready} ] && kill -0 $M 2>/dev/null; do sleep 0.1; done; "
              f"{sys.executable} -m vehicle_sim.commands run --xcp --no-reference --cycle nedc --duration {DURATION_S} "
              f"{' '.join(bus)} --log {log} --json > {tmp_path}/run.json; rr=$?; wait $M; rc=$?; "
              f"[ $rr -eq 0 ] || exit $rr; exit $rc")
    p = subprocess.run(["unshare", "-n", "sh", "-c", NETNS, "netns", "sh", "-c", script], capture_output=True,
                       text=True, timeout=600, cwd=ROOT)
    assert p.returncode == 0, p.stderr[-2000:]
    rep = json.loads((tmp_path / "run.json").read_text())
    assert rep["topology"] == "two processes"
    epk = _session_module().read_a2l(a2l)[0]
    _check_session(log, json.loads(out.read_text()), offline_switch_ticks, epk)


@pytest.mark.slow
@pytest.mark.skipif(not netns_ok(), reason=NETNS_WHY)
def test_scripts_xcp_rig_sh_runs_the_rig_and_a_master_on_a_machine_without_vcan0(tmp_path):
    """The one command docs/xcp.md shows first: its own namespace, the rig, pyxcp unlocking with the key."""
    p = subprocess.run([str(ROOT / "scripts" / "xcp_rig.sh"), "25"], capture_output=True, text=True, timeout=300,
                       cwd=ROOT, env={**os.environ, "XCP_RIG_OUT": str(tmp_path), "PYTHON": sys.executable})
    assert p.returncode == 0, p.stderr[-2000:]
    s = json.loads((tmp_path / "xcp_session.json").read_text())
    assert s["before"] == {"BM13.alpha_nm": 40.0, "BM13.beta_nm": 10.0}
    assert s["after"] == {"BM13.alpha_nm": 20.0, "BM13.beta_nm": 5.0}
    assert "Empty AML" not in p.stderr + p.stdout
