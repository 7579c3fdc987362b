#!/usr/bin/env bash
# Set up a virtual SocketCAN interface on a normal Linux machine (run as root).
#
#   sudo scripts/setup_vcan.sh [NAME] [TXQUEUELEN]     # default vcan0, 10000
#
# Loads the vcan module, creates the interface if needed, gives it a long
# transmit queue (lock-step bursts of ~20 frames a tick, a recorder that falls
# behind for a moment) and brings it up. Idempotent. On a machine whose kernel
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
ip -details link show "$NAME" | head -2
echo "setup_vcan: $NAME is up (try: python -m can.logger -i socketcan -c $NAME)"
