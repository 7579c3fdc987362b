"""``python -m vehicle_sim``: the plant as a process on a CAN bus (see ``vehicle_sim.node.main``)."""

import sys

from vehicle_sim.node.main import main

if __name__ == "__main__":
    sys.exit(main())
