"""``python -m sim_bridge``: the real-time simulator (see :mod:`sim_bridge.server`)."""

import sys

from sim_bridge.server import main

sys.exit(main())
