"""The shield's contract: ``[contract]`` (``ContractConfig``) and ``Contract``, the contract
resolved against its scenario (``resolve_contract``), which rejects a scenario outside it.

Part of the schema of ``visform_env.config``, validated in the same way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from visform_env.camera import pixel_variance
from visform_env.checks import bounded, check, is_finite, is_int

if TYPE_CHECKING:
    from visform_env.config import ScenarioConfig


#: Fields dropped from ``[contract]``, ``{field: why}``: a scenario file still setting one is
#: refused naming it (``visform_env.scenario``).
REMOVED = {
    "leader_turn_rate": "dropped (issue 23): no bound of the contract read it (the acceleration "
    "bound contract.leader_accel already holds the centripetal part); delete the line",
}


@dataclass(frozen=True)
class ContractConfig:
    """The assumptions under which the shield promises ``h >= 0`` for every leader whose QP was
    feasible (``visform.safety.filter`` derives the tightening from them; docs/contract.md).

    The scripted leader: speed at most ``leader_speed`` (m/s), acceleration (centripetal
    included) at most ``leader_accel`` (m/s^2); a leader that is itself a follower is bounded
    by ``shield.follower_leader_accel``. (No heading-rate bound: the acceleration bound holds
    the centripetal part and no term needs more; ``contract.leader_turn_rate``, which none
    read, was dropped, ``REMOVED``.)
    The camera: pixel noise of standard deviation at most ``pixel_std`` (px), at most
    ``missed_frames`` consecutive missed detections, a latency of at most ``delay_frames``
    frames, a focal length assumed within ``[focal_scale_min, focal_scale_max]`` of the true
    one, and a time step of at most ``max_dt`` (s). Camera fields left unset take the
    scenario's own ``[noise]`` (and ``estimator.coast_frames``): the contract then covers
    exactly the camera the scenario simulates. A scenario outside its contract is rejected
    before any step, naming the field."""

    leader_speed: float = 1.5
    leader_accel: float = 1.0
    pixel_std: float | None = None
    missed_frames: int | None = None
    delay_frames: int | None = None
    focal_scale_min: float | None = None
    focal_scale_max: float | None = None
    max_dt: float = 0.1

    def __post_init__(self) -> None:
        for name, unit in (("leader_speed", "m/s"), ("leader_accel", "m/s^2")):
            v = getattr(self, name)
            check(is_finite(v) and v >= 0, f"contract.{name}", v, f"a bound >= 0 ({unit})")
        if self.pixel_std is not None:  # noise.pixel_std's range: a larger bound overflows
            bounded(self.pixel_std, "contract.pixel_std", 0, 1000,
                    "a standard deviation >= 0 (pixels)", "pixels")  # fmt: skip
        for name in ("missed_frames", "delay_frames"):
            v = getattr(self, name)
            if v is not None:
                check(is_int(v) and 0 <= v <= 100, f"contract.{name}", v, "an integer in [0, 100]")
        for name in ("focal_scale_min", "focal_scale_max"):
            v = getattr(self, name)
            if v is not None:
                check(
                    is_finite(v) and 0.1 <= v <= 10, f"contract.{name}", v, "a ratio in [0.1, 10]"
                )
        lo, hi = self.focal_scale_min, self.focal_scale_max
        if lo is not None and hi is not None:
            check(lo <= hi, "contract.focal_scale_min", lo, f"<= contract.focal_scale_max = {hi}")
        check(
            is_finite(self.max_dt) and 0 < self.max_dt <= 1,
            "contract.max_dt",
            self.max_dt,
            "a step in (0, 1] s",
        )


@dataclass(frozen=True)
class Contract:
    """``ContractConfig`` resolved against its scenario: every bound a number (``resolve``)."""

    leader_speed: float
    leader_accel: float
    pixel_std: float
    round_pixels: bool
    missed_frames: int
    delay_frames: int
    focal_scale_min: float
    focal_scale_max: float
    max_dt: float
    #: The bound (m/s^2) on a following leader's acceleration its followers assume and its own
    #: shield enforces: ``shield.follower_leader_accel``, or where unset the delay's default
    #: (``default_follower_leader_accel``); 0: off.
    follower_leader_accel: float = 0.0

    @property
    def pixel_variance(self) -> float:
        """The pixel noise's variance (px^2) the contract covers, rounding's included: the camera
        model's ``visform_env.camera.pixel_variance`` (its one formula, which the simulated
        camera's noise also follows) at the contract's ``pixel_std`` and ``round_pixels``; the
        number the tracker's covariance and the shield's innovation allowance both use."""
        return pixel_variance(self.pixel_std, self.round_pixels)

    @property
    def focal_error(self) -> float:
        """The largest relative error of the assumed focal length, ``max |1 - s|``."""
        return max(abs(1.0 - self.focal_scale_min), abs(1.0 - self.focal_scale_max))


def steady_turn_accel(v: float, omega: float, dt: float) -> float:
    """The second difference of a unicycle's sampled position, divided by ``dt^2`` (m/s^2),
    while it holds the input ``(v, omega)``: each step's chord ``2 |v| sin(|omega| dt / 2) /
    |omega|`` turns by ``omega dt``, so the difference is ``4 |v| sin^2(omega dt / 2) /
    (|omega| dt^2)`` (``|v omega|`` to first order: the centripetal acceleration)."""
    x = 0.5 * abs(omega) * dt
    if x < 1e-8:
        return abs(v) * abs(omega)
    return 2.0 * abs(v) * math.sin(x) ** 2 / (x * dt)


def station_keeping_accel(config: ScenarioConfig) -> float:
    """The least ``shield.follower_leader_accel`` (m/s^2) the shield can enforce on a follower
    that leads another (``visform.safety.filter_kernels.rate_box_point``): the steady turn at the
    robots' limits (holding any input must stay within the bound, or the rate box around it
    holds no input that does), plus twice the scripted leader's acceleration bound, so that
    from any input the rate box leaves a speed change of at least ``contract.leader_accel``
    per second (half the budget beyond the turn goes to the speed): the follower can keep
    station behind a leader that manoeuvres as the contract allows."""
    r = config.robot
    turn = steady_turn_accel(max(abs(r.v_min), abs(r.v_max)), r.omega_max, config.drive().dt)
    return turn + 2.0 * config.contract.leader_accel


#: The following leaders' acceleration bound (m/s^2) without delay: what
#: ``default_follower_leader_accel`` gives at ``delay_frames = 0`` (issue 17: with it no
#: violation remained in 5 scenarios x 2 policies x 10 seeds).
FOLLOWER_LEADER_ACCEL = 10.0


def default_follower_leader_accel(config: ScenarioConfig, delay_frames: int) -> float:
    """``shield.follower_leader_accel`` where it is unset (m/s^2): ``FOLLOWER_LEADER_ACCEL``
    scaled so that a following leader's unseen displacement over the prediction's shortest
    horizon, ``j0 = 1 + delay_frames`` frames (``e = a dt^2 j0 (j0 + 1) / 2``,
    ``visform.safety.filter``), is the one ``FOLLOWER_LEADER_ACCEL`` gives at ``j0 = 1``:
    ``2 FOLLOWER_LEADER_ACCEL / (j0 (j0 + 1))``, but never below what station keeping needs
    (``station_keeping_accel``). The bound trades two things: a follower that leads another
    keeps its own leader in view better with a wide rate box, the follower behind it better
    with a small ``e``; without delay the first wins, under delay the second (``e`` grows as
    ``j0^2``). Measured on the stress grid, seeds 0-1 (issue 23): 5 m/s^2 in place of 10 on
    every variant raised the faulted class 95.86% -> 97.08% (``delay4`` 93.6% -> 98.0%,
    ``combined`` 89.9% -> 92.7%) and lowered the perfect camera's 99.45% -> 99.24%
    (``stationary0.6`` 99.9% -> 90.9%), and lowered dropout- or noise-only variants (no delay)
    by up to 1.2 points: the delay, not the other faults, is what decides it. With the robots'
    default limits ``j0 >= 2`` already gives station keeping's floor (5.0 m/s^2)."""
    j0 = 1 + int(delay_frames)
    return max(station_keeping_accel(config), 2.0 * FOLLOWER_LEADER_ACCEL / (j0 * (j0 + 1)))


def follower_leader_bound(config: ScenarioConfig, shield=None) -> float:
    """The following leaders' acceleration bound (m/s^2) for the shield options ``shield``
    (default: the scenario's ``[shield]``): its ``follower_leader_accel``, or where unset the
    scenario contract's (``Contract.follower_leader_accel``, the delay's default)."""
    a = (config.shield if shield is None else shield).follower_leader_accel
    return config.resolved_contract.follower_leader_accel if a is None else float(a)


def resolve_contract(config: ScenarioConfig, leader_bounds: tuple[float, float, float]) -> Contract:
    """The scenario's contract with its unset camera fields taken from ``[noise]``, checked
    against the scenario (``leader_bounds``: ``trajectory_bounds`` of its leader, which the
    caller computes once): a scenario that breaks its own contract fails naming the field."""
    c, noise = config.contract, config.noise
    pick = lambda v, default: default if v is None else v  # noqa: E731
    delay = pick(c.delay_frames, noise.delay_frames)
    a_set = config.shield.follower_leader_accel
    out = Contract(
        leader_speed=c.leader_speed,
        leader_accel=c.leader_accel,
        pixel_std=pick(c.pixel_std, noise.pixel_std),
        round_pixels=noise.round_pixels,
        missed_frames=pick(c.missed_frames, config.estimator.coast_frames),
        delay_frames=delay,
        focal_scale_min=pick(c.focal_scale_min, min(noise.focal_scale, 1.0)),
        focal_scale_max=pick(c.focal_scale_max, max(noise.focal_scale, 1.0)),
        max_dt=c.max_dt,
        follower_leader_accel=(default_follower_leader_accel(config, delay) if a_set is None
                               else float(a_set)),
    )  # fmt: skip
    speed, accel, _ = leader_bounds  # (its heading rate enters no bound: REMOVED)
    slack = 1e-9  # sampled bounds of an exactly bounded path may round above the bound
    for name, value, bound in (
        ("leader_speed", speed, out.leader_speed),
        ("leader_accel", accel, out.leader_accel),
    ):
        check(
            value <= bound * (1 + slack) + slack,
            f"contract.{name}",
            bound,
            f"a bound >= the scenario's leader ({config.leader.trajectory}) {value:.4g}"
            + ("; its corners are sharp: set leader.turn_rate" if math.isinf(value) else ""),
        )
    check(
        noise.pixel_std <= out.pixel_std,
        "contract.pixel_std",
        out.pixel_std,
        f"a bound >= noise.pixel_std = {noise.pixel_std}",
    )
    check(
        noise.delay_frames <= out.delay_frames,
        "contract.delay_frames",
        out.delay_frames,
        f"a bound >= noise.delay_frames = {noise.delay_frames}",
    )
    check(
        out.missed_frames <= config.estimator.coast_frames,
        "contract.missed_frames",
        out.missed_frames,
        f"at most estimator.coast_frames = {config.estimator.coast_frames} (the tracker "
        "drops a leader after that many missed frames)",
    )
    check(
        out.focal_scale_min <= noise.focal_scale <= out.focal_scale_max,
        "contract.focal_scale_min",
        (out.focal_scale_min, out.focal_scale_max),
        f"a range holding noise.focal_scale = {noise.focal_scale}",
    )
    a = out.follower_leader_accel
    need = station_keeping_accel(config)
    check(
        a == 0 or a >= need,
        "shield.follower_leader_accel",
        a,
        f">= {need:.4g} m/s^2 (or 0: off), what robot.v_max/v_min = "
        f"{config.robot.v_max}/{config.robot.v_min}, robot.omega_max = {config.robot.omega_max}"
        f" and contract.leader_accel = {config.contract.leader_accel} need for a follower that "
        "leads another to keep station within it (a steady turn at the limits plus twice the "
        "leader's acceleration)",
    )
    dt = config.drive().dt
    check(
        dt <= out.max_dt,
        "contract.max_dt",
        out.max_dt,
        f"a bound >= episode.dt = {dt}",
    )
    return out
