#!/usr/bin/env python3
"""Regenerate the golden log that tests/bench/test_rig.py replays against the current ECU.

    python scripts/make_golden_log.py --overwrite

Run it on purpose when the ECU's behaviour is meant to change (and say why in
the commit): it records a lock-step run of the first 30 s of NEDC with BM13
on the embedded virtual bus. The test then checks that the ECU still answers
the recorded plant frames byte for byte as it did.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dbc.common.cli import OneLineParser  # noqa: E402
from vehicle_sim.commands import main  # noqa: E402

GOLDEN = ROOT / "tests" / "golden" / "nedc_30s_bm13_lockstep.mcap"

if __name__ == "__main__":
    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--overwrite", action="store_true", help="replace the golden log (it is never replaced without)")
    a = ap.parse_args()
    GOLDEN.parent.mkdir(parents=True, exist_ok=True)
    rc = main(["run", "--cycle", "nedc", "--duration", "30", "--strategy", "BM13", "--mode", "lockstep",
               "--embedded", "--log", str(GOLDEN), *(["--overwrite"] if a.overwrite else [])])
    if rc == 0:
        print(f"wrote {GOLDEN} ({GOLDEN.stat().st_size / 1e6:.2f} MB)")
    sys.exit(rc)
