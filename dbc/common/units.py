"""The rig's time base and the one unit conversion every node needs, defined once.

* ``TICK_S``: the 10 ms tick - the cycle time of the command and sensor frames
  in ``opener.dbc``, the ECU's fixed step, the plant's integration step and the
  lock-step protocol's unit of time (tick k is k x 10 ms of simulated time);
  ``TICKS_PER_S`` of them make the second of the once-a-second diagnostics.
* ``RPM``: rad/s per rpm. The DBC carries motor speeds in rpm; the plant and the
  ECU's physics compute in rad/s.
"""

from __future__ import annotations

import math

TICK_S = 0.01
TICKS_PER_S = round(1.0 / TICK_S)   # what "once a second" counts in ticks (the diagnostics' period)
RPM = math.pi / 30.0          # rad/s per rpm
RAD_S_TO_RPM = 30.0 / math.pi  # rpm per rad/s
