"""The visibility safety filter: the pixel-space barrier (eq. 12), the CBF-QP (eq. 13) and the
wrappers that put it in front of visform's envs (``SafetyShield``, ``GymSafetyShield``,
``BatchedSafetyShield``)."""

from __future__ import annotations

from visform.safety.filter import FilterResult, SafetyFilter
from visform.safety.qp import QPStatus, solve_cbf_qp
from visform.safety.shield import BatchedSafetyShield, GymSafetyShield, SafetyShield

__all__ = [
    "BatchedSafetyShield",
    "FilterResult",
    "GymSafetyShield",
    "QPStatus",
    "SafetyFilter",
    "SafetyShield",
    "solve_cbf_qp",
]
