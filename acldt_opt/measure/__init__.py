"""The loop measurement on the ``acldt_opt`` side (``acldt measure``, docs/measure.md): where the
test points are (:mod:`.plan`), the bench run that injects them and records the answer
(:mod:`.runner`, and its in-process twin), the loop transfer and margins estimated from the record
(:mod:`.estimate`) and the picture (:mod:`.plot`).

The process-side parts stay with their process: the injection and the measurement telemetry run in
the flight software (``flight_sw/injection.py``, ``flight_sw/measurement.py``), the frames and their
authentication are the bus contract (``bus_defs/measure_ctrl.py``).

Imports :mod:`acldt_opt.analysis` and :mod:`acldt_opt.bench` (the runner drives the bench), nothing
above them (tests/test_structure.py).
"""
