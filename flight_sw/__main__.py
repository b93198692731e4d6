"""``python -m flight_sw``: the flight-software process (see :mod:`flight_sw.node`)."""

import os
import sys

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # small matrices: one BLAS thread (acldt_opt/cli/__init__.py)

from flight_sw.node import main  # noqa: E402

sys.exit(main())
