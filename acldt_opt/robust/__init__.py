"""Robustness: Monte Carlo dispersion campaigns (on Dask) and the off-nominal robustness report.

Imports :mod:`acldt_opt.analysis` only (tests/test_structure.py). docs/robustness.md.
"""
