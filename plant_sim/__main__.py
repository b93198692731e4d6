"""``python -m plant_sim``: the plant process (see :mod:`plant_sim.node`)."""

import os
import sys

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # small matrices: one BLAS thread (acldt_opt/cli/__init__.py)

from plant_sim.node import main  # noqa: E402

sys.exit(main())
