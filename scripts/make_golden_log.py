#!/usr/bin/env python3
"""Regenerate the golden log that tests/bench/test_rig.py replays against the current ECU.

    python scripts/make_golden_log.py

Run it on purpose when the ECU's behaviour is meant to change (and say why in
the commit): it records a lock-step run of the first 30 s of NEDC with BM13
on the embedded virtual bus. The test then checks that the ECU still answers
the recorded plant frames byte for byte as it did.
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vehicle_sim.commands import main  # noqa: E402

GOLDEN = ROOT / "tests" / "golden" / "nedc_30s_bm13_lockstep.mcap"

if __name__ == "__main__":
    GOLDEN.parent.mkdir(parents=True, exist_ok=True)
    rc = main(["run", "--cycle", "nedc", "--duration", "30", "--strategy", "BM13", "--mode", "lockstep",
               "--embedded", "--log", str(GOLDEN)])
    print(f"wrote {GOLDEN} ({GOLDEN.stat().st_size / 1e6:.2f} MB)")
    sys.exit(rc)
