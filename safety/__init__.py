"""The visibility safety filter: the pixel-space barrier (eq. 12), the CBF-QP (eq. 13) and the
``SafetyShield`` wrapper for visform envs."""

from __future__ import annotations

__all__ = ["QPStatus", "SafetyFilter", "SafetyShield", "solve_cbf_qp"]


def __getattr__(name: str):
    # imported on first use: the shield pulls in the env, which itself uses safety.barrier
    if name == "SafetyShield":
        from safety.shield import SafetyShield

        return SafetyShield
    if name == "SafetyFilter":
        from safety.filter import SafetyFilter

        return SafetyFilter
    if name in ("solve_cbf_qp", "QPStatus"):
        from safety import qp

        return getattr(qp, name)
    raise AttributeError(f"module 'safety' has no attribute {name!r}")
