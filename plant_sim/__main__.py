"""``python -m plant_sim``: the plant process (see :mod:`plant_sim.node`)."""

import sys

from plant_sim.node import main

sys.exit(main())
