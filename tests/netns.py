"""The private network namespace the two-process tests run python-can's udp_multicast in
(this kernel has no CAN; nothing may leave loopback outside a namespace a test made)."""

from __future__ import annotations

import os
import shutil
import subprocess

# Inside ``unshare -n``: loopback up and multicast routed over it, then the command.
NETNS = "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo && exec \"$@\""
NETNS_WHY = "needs root, unshare, ip and msgpack for udp_multicast in a private network namespace"


def netns_ok() -> bool:
    """Whether this machine lets a test make a private network namespace for udp_multicast."""
    if os.geteuid() != 0 or not shutil.which("unshare") or not shutil.which("ip"):
        return False
    try:
        import msgpack  # noqa: F401 - python-can's udp_multicast needs it (a test dependency)
    except ImportError:
        return False
    return subprocess.run(["unshare", "-n", "true"], capture_output=True).returncode == 0
