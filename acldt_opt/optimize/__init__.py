"""Optimisers of the autopilot's design parameters: the study's ACLDT (spec §5) and modern methods.

Public names: :class:`Problem` (the evaluator of one case), :func:`run_acldt`, :func:`run_modern`.
"""

from .problem import Problem, Result

__all__ = ["Problem", "Result"]
