#!/usr/bin/env bash
# Set up a virtual SocketCAN interface on a normal Linux machine (run as root).
#
#   sudo scripts/setup_vcan.sh [NAME] [TXQUEUELEN]     # default vcan0, 10000
#
# Loads the vcan module, creates the interface if needed, gives it a long
# transmit queue (lock-step bursts of ~20 frames a tick, a recorder that falls
# behind for a moment), raises net.core.rmem_max so that a recorder may ask for
# a large receive buffer, and brings it up. Idempotent. On a machine whose kernel
# has no CAN support at all, use scripts/vcan_vm.sh instead.
set -euo pipefail
NAME=${1:-vcan0}
QLEN=${2:-10000}
if [ "$(id -u)" != 0 ]; then
  echo "setup_vcan: needs root (sudo $0 $*)" >&2
  exit 1
fi
if ! modprobe vcan 2>/dev/null && ! grep -qw vcan /proc/modules 2>/dev/null; then
  echo "setup_vcan: cannot load the vcan module; this kernel may have no CAN support (try scripts/vcan_vm.sh)" >&2
  exit 1
fi
if ! ip link show "$NAME" >/dev/null 2>&1; then
  ip link add dev "$NAME" type vcan
fi
ip link set "$NAME" txqueuelen "$QLEN"
ip link set "$NAME" up
# A recorder not running as root gets at most net.core.rmem_max of receive buffer
# (208 KiB by default, ~400 frames): too little to ride out a stall. 8 MiB.
if [ "$(cat /proc/sys/net/core/rmem_max)" -lt 8388608 ]; then
  sysctl -q -w net.core.rmem_max=8388608
fi
ip -details link show "$NAME" | head -2
echo "setup_vcan: $NAME is up (try: python -m can.logger -i socketcan -c $NAME)"
