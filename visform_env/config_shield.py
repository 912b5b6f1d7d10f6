"""The scenario's shield sections: ``[barrier]`` (eq. 12) and ``[shield]`` (the CBF-QP, eq. 13).

Part of the schema of ``visform_env.config`` (which assembles ``ScenarioConfig``), validated in
the same way; the assumptions the shield's promise rests on are ``visform_env.contract``.
"""

from __future__ import annotations

from dataclasses import dataclass

from visform_env.checks import bounded, check, is_finite, is_int

SOLVER_EXACT = "exact"


@dataclass(frozen=True)
class BarrierConfig:
    """eq. (12). k = 4: the superellipse hugs the image rectangle more closely than the
    ellipse (k = 2) while keeping the gradient moderate at the border."""

    k: int = 4

    def __post_init__(self) -> None:
        check(
            is_int(self.k)
            and not isinstance(self.k, bool)
            and self.k >= 2
            and self.k % 2 == 0
            and self.k <= 64,
            "barrier.k",
            self.k,
            "an even integer in [2, 64]",
        )


@dataclass(frozen=True)
class ShieldConfig:
    """The CBF-QP of eq. (13); see ``visform.safety.filter`` for the meaning of each field.

    ``cbf_rate`` is the rate of the class-K function ``alpha(h) = cbf_rate h`` (the paper's
    gamma; renamed so it is not mistaken for PPO's discount ``train.gamma``; ``shield.gamma`` is
    refused with a message naming the new field). ``condition = "discrete"`` enforces
    ``h(r_{k+1}) >= margin + (1 - cbf_rate dt)(h - margin)`` on the exact one-step prediction
    (linearised ``iterations`` times); ``"continuous"`` is eq. (13) as written.
    ``observe = "camera"`` uses only what the follower measures (tracked by
    ``[estimator]``); ``"ground_truth"`` the true relative state and leader velocity (ablation).
    ``robust`` tightens the discrete condition by that many standard deviations of the predicted
    barrier, from the estimator's covariance (0: off). ``follower_leader_accel`` (m/s^2) bounds
    how hard a leader that is itself a follower may manoeuvre between two frames: the discrete
    condition is tightened against a displacement of up to ``a dt^2`` a frame of those leaders,
    whose next move a camera cannot predict (0: off; combined with ``robust``, see
    ``visform.safety.barrier.barrier_tightening``), and the shield enforces it on every follower
    that leads another, with a rate box around its last input (``visform.safety.filter_kernels.
    rate_box_point``); ``visform_env.contract`` refuses a bound below what that box needs
    (``station_keeping_accel``). Unset, it is ``visform_env.contract.
    default_follower_leader_accel``: 10 m/s^2 without delay, scaled down with the camera's delay
    (as the followers' unseen displacement grows with it) to station keeping's floor (5.0 m/s^2
    with the default robots from one frame of delay on). Without the bound a manoeuvring R2
    pushed R3's barrier below zero on random_triangle (1 seed in 10, nominal controller); with
    10 m/s^2 no violation remained in 5 scenarios x 2 policies x 10 seeds. ``margin`` is in
    barrier units: with k = 4, h = 0.05 sits 1.3% of the half-width inside the image edge. With
    ``recovery`` a follower that has lost a leader (no row) is proposed, instead of its policy's
    input, to stop translating and turn towards the leader's last estimated bearing at up to
    ``recovery_turn_rate`` (rad/s) until it sees it again; its other leader's row still holds
    (and while it does, the follower backs up instead of stopping: ``visform.safety.
    filter_kernels.RECOVERY_BACK_SPEED``)."""

    cbf_rate: float = 2.0
    margin: float = 0.05
    condition: str = "discrete"
    iterations: int = 2
    solver: str = SOLVER_EXACT
    slack_weight: float = 1e4
    observe: str = "camera"
    robust: float = 2.0
    follower_leader_accel: float | None = None
    recovery: bool = True
    recovery_turn_rate: float = 1.0

    def __post_init__(self) -> None:
        bounded(
            self.cbf_rate, "shield.cbf_rate", 0, 1000, "alpha(h) = cbf_rate h with cbf_rate > 0",
            "1/s", open_lo=True,
        )  # fmt: skip
        check(
            is_finite(self.margin) and 0 <= self.margin < 1,
            "shield.margin",
            self.margin,
            "a barrier margin in [0, 1)",
        )
        check(
            self.condition in ("discrete", "continuous"),
            "shield.condition",
            self.condition,
            "'discrete' or 'continuous'",
        )
        check(
            is_int(self.iterations) and 1 <= self.iterations <= 10,
            "shield.iterations",
            self.iterations,
            "an integer in [1, 10]",
        )
        check(
            isinstance(self.solver, str) and self.solver != "",
            "shield.solver",
            self.solver,
            "'exact' or a qpsolvers solver name",
        )
        bounded(self.slack_weight, "shield.slack_weight", 0, 1e12, "> 0", open_lo=True)
        check(
            self.observe in ("camera", "ground_truth"),
            "shield.observe",
            self.observe,
            "'camera' or 'ground_truth'",
        )
        check(
            is_finite(self.robust) and 0 <= self.robust <= 10,
            "shield.robust",
            self.robust,
            "a number of standard deviations in [0, 10]",
        )
        if self.follower_leader_accel is not None:
            bounded(
                self.follower_leader_accel, "shield.follower_leader_accel", 0, 1000,
                ">= 0 (m/s^2, 0: off; unset: the delay's default)", "m/s^2",
            )  # fmt: skip
        check(isinstance(self.recovery, bool), "shield.recovery", self.recovery, "true or false")
        check(
            is_finite(self.recovery_turn_rate) and self.recovery_turn_rate > 0,
            "shield.recovery_turn_rate",
            self.recovery_turn_rate,
            "> 0 (rad/s)",
        )
