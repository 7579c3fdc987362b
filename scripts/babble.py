#!/usr/bin/env python3
"""A babbling node: random CAN frames at a fixed rate on a bus, as can-utils' ``cangen``.

    python scripts/babble.py -i udp_multicast -c 239.74.163.2 --rate 2000 [--ids random|rig] [--seconds S]

``--ids random`` (``cangen -I r -L r -D r``): random 11-bit ids, lengths and data;
``--ids rig``: only the rig's own ids (dbc/opener.dbc), random payloads of each message's
length - frames the nodes' acceptance filters let through, and which must be refused
as forged. Paced against absolute deadlines (a burst catches up after a stall), until
--seconds or SIGTERM; the last line on stdout is one JSON object: frames sent, send errors.
"""

from __future__ import annotations

import argparse
import json
import random
import signal
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dbc.bus.frames import frame
from dbc.bus.opening import open_bus  # noqa: E402
from dbc.bus.options import add_bus_args, resolve
from dbc.codec import default_codec  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_bus_args(ap)
    ap.add_argument("--rate", type=float, default=2000.0, help="frames per second (default 2000, cangen -g 0.5)")
    ap.add_argument("--ids", choices=("random", "rig"), default="random")
    ap.add_argument("--seconds", type=float, default=None, help="stop after this long (default: until SIGTERM)")
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args(argv)
    rng = random.Random(a.seed)
    codec = default_codec()
    rig = [(m.frame_id, m.length) for m in codec.messages]
    bus = open_bus(resolve(a))
    stop = {"now": False}
    signal.signal(signal.SIGTERM, lambda *_: stop.update(now=True))
    signal.signal(signal.SIGINT, lambda *_: stop.update(now=True))
    period = 1.0 / a.rate
    t0 = time.monotonic()
    t_end = t0 + a.seconds if a.seconds else None
    sent = errors = 0
    k = 0
    while not stop["now"]:
        now = time.monotonic()
        if t_end is not None and now >= t_end:
            break
        due = t0 + k * period
        if due > now:
            time.sleep(min(due - now, 0.05))
            continue
        if a.ids == "rig":
            fid, n = rng.choice(rig)
        else:
            fid, n = rng.randrange(0x800), rng.randrange(9)
        try:
            bus.send(frame(fid, rng.randbytes(n)))
            sent += 1
        except Exception:  # noqa: BLE001 - a full queue or a bus gone: counted, the babble goes on
            errors += 1
        k += 1
    bus.shutdown()
    print(json.dumps({"sent": sent, "send_errors": errors, "seconds": round(time.monotonic() - t0, 3)}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
