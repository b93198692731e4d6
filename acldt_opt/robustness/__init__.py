"""Robustness: everything about the designs away from the nominal vehicle.

* Monte Carlo dispersion campaigns on Dask (:mod:`.dispersion`, :mod:`.montecarlo`, :mod:`.campaign`;
  their speed: :mod:`.campaign_benchmark`);
* the off-nominal conditions study (:mod:`.offnominal`: ``acldt report --robustness``);
* robust design (:mod:`.design`: ``acldt optimize --robust``) and its comparison with the
  nominal-only designs (:mod:`.design_report`: ``acldt report --robustness --robust-design``).

The robust evaluator the optimisers run on stays in :mod:`acldt_opt.analysis.robust_evaluator`:
:mod:`acldt_opt.optimize.methods` builds its problems, and ``optimize`` may not import this package.

Imports :mod:`acldt_opt.analysis` and :mod:`acldt_opt.optimize` (robust design runs the registered
optimisers), never ``bench``, ``record``, ``report`` or ``cli`` (tests/test_structure.py).
docs/robustness.md.
"""
