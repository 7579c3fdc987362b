#!/bin/sh
# The rig with an XCP master, on a machine without vcan0: python-can's udp_multicast inside a
# private network namespace (nothing leaves it), the two-process rig with --xcp, and
# scripts/xcp_session.py calibrating BM13's alpha/beta live, all in that namespace.
#
#   sudo scripts/xcp_rig.sh [SECONDS] [-- xcp_session.py options]
#
# Needs root (unshare -n), ip, and the xcp extra (pip install -e '.[xcp]': pyxcp, pya2ldb, msgpack).
# Writes em.a2l, logs/xcp_rig.mcap and xcp_session.json in the repository (XCP_RIG_OUT=DIR: there).
set -eu
here=$(cd "$(dirname "$0")/.." && pwd)
seconds=${1:-60}
[ $# -gt 0 ] && shift
[ "${1:-}" = "--" ] && shift
py=${PYTHON:-python3}
if [ -z "${OPENER_XCP_NETNS:-}" ]; then
    command -v unshare >/dev/null || { echo "xcp_rig.sh: needs unshare (util-linux)" >&2; exit 2; }
    command -v ip >/dev/null || { echo "xcp_rig.sh: needs ip (iproute2)" >&2; exit 2; }
    OPENER_XCP_NETNS=1 exec unshare -n sh -c \
        'ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo && exec "$@"' \
        sh "$0" "$seconds" -- "$@"
fi
bus="-i udp_multicast -c 239.74.163.2"
out=${XCP_RIG_OUT:-$here}
cd "$here"
"$py" -m vehicle_sim.commands a2l "$out/em.a2l" --overwrite >&2
mkdir -p "$out/logs"
ready="$out/.xcp_session.ready"
rm -f "$ready"
# shellcheck disable=SC2086 # $bus is two options
"$py" scripts/xcp_session.py $bus --a2l "$out/em.a2l" --set BM13.alpha_nm=20 --set BM13.beta_nm=5 \
    --at-tick 1000 --atomic --until-tick "$((seconds * 100 - 300))" --json "$out/xcp_session.json" \
    --ready "$ready" "$@" &
master=$!
# The rig starts once the master is connecting: a lock-step drive runs faster than real time and
# does not wait for a master, so on a loaded machine it could end before pyxcp and the A2L are loaded.
waited=0
while [ ! -e "$ready" ]; do
    if ! kill -0 "$master" 2>/dev/null; then wait "$master"; exit $?; fi
    waited=$((waited + 1))
    if [ "$waited" -gt 1200 ]; then
        echo "xcp_rig.sh: the XCP master did not start connecting in 120 s" >&2
        kill "$master"
        exit 1
    fi
    sleep 0.1
done
rm -f "$ready"
# shellcheck disable=SC2086
"$py" -m vehicle_sim.commands run --xcp --cycle nedc --duration "$seconds" --no-reference $bus \
    --log "$out/logs/xcp_rig.mcap" --overwrite
wait "$master"
