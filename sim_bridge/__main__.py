"""``python -m sim_bridge``: the real-time simulator (see :mod:`sim_bridge.cli`)."""

import sys

from sim_bridge.cli import main

sys.exit(main())
