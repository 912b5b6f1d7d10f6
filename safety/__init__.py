"""The visibility safety filter: the pixel-space barrier (eq. 12), the CBF-QP (eq. 13) and the
wrappers that put it in front of visform's envs (``SafetyShield``, ``BatchedSafetyShield``)."""

from __future__ import annotations

__all__ = ["BatchedSafetyShield", "QPStatus", "SafetyFilter", "SafetyShield", "solve_cbf_qp"]


def __getattr__(name: str):
    # imported on first use: the shield pulls in the env, which itself uses safety.barrier
    # (visform_env.core -> safety.barrier, until the barrier moves down into visform_env)
    if name in ("SafetyShield", "BatchedSafetyShield"):
        from safety import shield

        return getattr(shield, name)
    if name == "SafetyFilter":
        from safety.filter import SafetyFilter

        return SafetyFilter
    if name in ("solve_cbf_qp", "QPStatus"):
        from safety import qp

        return getattr(qp, name)
    raise AttributeError(f"module 'safety' has no attribute {name!r}")
