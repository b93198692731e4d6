"""``python -m flight_sw``: the flight-software process (see :mod:`flight_sw.node`)."""

import sys

from flight_sw.node import main

sys.exit(main())
