"""``python -m vehicle_sim.commands``: ``opener``, for a checkout without the console script."""

import sys

from vehicle_sim.commands import main

if __name__ == "__main__":
    sys.exit(main())
