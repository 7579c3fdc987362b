"""The fault matrix as tests: every scenario's expected reaction, measured from its MCAP log.

The one-process scenarios run on python-can's virtual bus. Those that kill a
process need two processes on a shared bus: here, python-can's udp_multicast
bus inside a network namespace of the test's own (root and iproute2 needed),
so no datagram leaves loopback; over real SocketCAN they run in test_vcan.py.
The attacks are test_attacks.py's.
"""

import json
import subprocess
import sys

import pytest

from tests.netns import NETNS, netns_ok
from vehicle_sim.bench.rig.fault_matrix.judge import TIMING_PREFIX
from vehicle_sim.bench.rig.fault_matrix.run import run_scenario
from vehicle_sim.bench.rig.fault_matrix.scenarios import SCENARIOS

# The attacks (scenarios "attack: ...") run in test_attacks.py, all of them in one run per topology,
# judged by the same code, against one attack-free run shared by its tests.
EMBEDDED = [s for s in SCENARIOS if not s.processes and not s.attacks]
PROCESSES = [s for s in SCENARIOS if s.processes and not s.attacks]


def _failed(o) -> str:
    return "; ".join(f"{what}: {detail}" for what, ok, detail in o.checks if not ok)


@pytest.mark.parametrize("sc", EMBEDDED, ids=[s.name for s in EMBEDDED])
def test_scenario_reacts_as_expected(sc, tmp_path):
    o = run_scenario(sc, None, tmp_path)
    assert o.passed, _failed(o)
    assert o.checks, "a scenario without checks cannot fail"


def test_the_matrix_notices_a_wrong_expectation(tmp_path):
    """The judge is not a rubber stamp: a 1 s pedal loss judged as 'no reaction' fails."""
    import dataclasses

    from firmware_py.core.signals import EcuMode

    sc = next(s for s in SCENARIOS if s.name == "pedals lost 1 s")
    wrong = dataclasses.replace(sc, expect=dataclasses.replace(sc.expect, worst_mode=EcuMode.NORMAL))
    o = run_scenario(wrong, None, tmp_path)
    assert not o.passed and "worst mode normal" in _failed(o)


@pytest.mark.skipif(not netns_ok(), reason="needs root, unshare, ip and msgpack for udp_multicast in a private network namespace")
@pytest.mark.parametrize("sc", PROCESSES, ids=[s.name for s in PROCESSES])
def test_process_kill_scenario_in_a_private_network_namespace(sc, tmp_path, root):
    cmd = ["unshare", "-n", "sh", "-c", NETNS, "sh", sys.executable, str(root / "scripts" / "fault_matrix.py"),
           "-i", "udp_multicast", "-c", "239.74.163.2", "--only", sc.name, "--workdir", str(tmp_path), "--json"]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=root)
    assert "Traceback" not in p.stderr and p.stdout.strip(), p.stderr
    [o] = [x for x in json.loads(p.stdout) if x["scenario"] == sc.name]
    # Keeping the 10 ms step is a timing target: the script measures and prints it
    # (docs/fault_matrix.md); a test on a shared 2-core machine only reports it.
    timing = [c for c in o["checks"] if c["what"].startswith(TIMING_PREFIX)]
    for c in timing:
        print(f"\n{sc.name}: {c['what']}: {'yes' if c['ok'] else 'no'} ({c['detail']}; ECU lateness p99 "
              f"{o['ecu_lateness_p99_us']:.0f} us)")
    bad = [c for c in o["checks"] if not c["ok"] and c not in timing]
    assert not bad, bad or p.stderr
    assert o["two_process"] and o["checks"]
