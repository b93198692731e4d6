"""Vehicle work on the ``acldt_opt`` side: the calibration of the vehicle data to the study's
published margins and Max α (:mod:`.calibrate`, ``acldt calibrate``).

The vehicle itself (its data, schema and files) is :mod:`plant_sim.vehicle`; the calibration needs
the evaluator, and ``plant_sim`` may not import ``acldt_opt``, so it lives here. Imports
:mod:`acldt_opt.analysis` only (tests/test_structure.py). docs/vehicle.md.
"""
