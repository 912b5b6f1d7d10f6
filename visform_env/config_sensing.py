"""The scenario's sensing sections: ``[camera]``, ``[noise]`` and ``[estimator]``.

Part of the schema of ``visform_env.config`` (which assembles ``ScenarioConfig``), validated in
the same way; degrees appear only here, at the user-facing edge.
"""

from __future__ import annotations

from dataclasses import dataclass

from visform_env.camera import Intrinsics
from visform_env.checks import bounded, check, is_finite, is_int


@dataclass(frozen=True)
class CameraConfig:
    """The camera, eqs. (4) to (6). 640 x 480 with a horizontal half-FOV of 55 deg (paper)
    gives a_m = a_n = 224.1 px and a vertical half-FOV of 47 deg. The paper does not give the
    feature height; 0.5 m keeps a leader visible down to 0.47 m range. With ``occlusion`` a
    leader's feature point is not detected while another robot's body (``[bodies]``) stands in
    the line of sight (``visform_env.occlusion``, in 3-D); the paper's camera sees through
    robots (``occlusion = false`` in its two scenarios)."""

    width: int = 640
    height: int = 480
    fov_deg: float = 55.0
    feature_height: float = 0.5
    occlusion: bool = True

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            v = getattr(self, name)
            check(
                is_int(v) and 2 <= v <= 8192 and v % 2 == 0,
                f"camera.{name}",
                v,
                "an even integer >= 2 (pixels) and at most 8192",
            )
        check(
            is_finite(self.fov_deg) and 0 < self.fov_deg < 90,
            "camera.fov_deg",
            self.fov_deg,
            "a half field of view in (0, 90) degrees",
        )
        bounded(
            self.feature_height, "camera.feature_height", 0, 100, "a height > 0 (m)", "m",
            open_lo=True,
        )  # fmt: skip
        check(isinstance(self.occlusion, bool), "camera.occlusion", self.occlusion,
              "true or false")  # fmt: skip

    def intrinsics(self, focal_scale: float = 1.0) -> Intrinsics:
        return Intrinsics.from_fov(
            self.width, self.height, self.fov_deg, self.feature_height, focal_scale
        )


@dataclass(frozen=True)
class NoiseConfig:
    """Camera imperfections, all off by default. ``focal_scale`` is the ratio of the focal
    length the follower assumes to the true one (calibration mismatch); the image itself is
    unaffected, only what the follower reconstructs from it."""

    pixel_std: float = 0.0
    round_pixels: bool = False
    dropout: float = 0.0
    focal_scale: float = 1.0
    delay_frames: int = 0

    def __post_init__(self) -> None:
        bounded(
            self.pixel_std, "noise.pixel_std", 0, 1000, "a standard deviation >= 0 (pixels)",
            "pixels",
        )  # fmt: skip
        check(
            isinstance(self.round_pixels, bool),
            "noise.round_pixels",
            self.round_pixels,
            "true or false",
        )
        check(
            is_finite(self.dropout) and 0 <= self.dropout < 1,
            "noise.dropout",
            self.dropout,
            "a probability in [0, 1)",
        )
        check(
            is_finite(self.focal_scale) and 0.1 <= self.focal_scale <= 10,
            "noise.focal_scale",
            self.focal_scale,
            "a ratio in [0.1, 10]",
        )
        check(
            is_int(self.delay_frames) and 0 <= self.delay_frames <= 100,
            "noise.delay_frames",
            self.delay_frames,
            "an integer in [0, 100]",
        )

    @property
    def any(self) -> bool:
        """Whether a step draws random numbers (pixel noise or dropout)."""
        return self.pixel_std > 0 or self.dropout > 0


@dataclass(frozen=True)
class EstimatorConfig:
    """How a follower tracks its leaders from its images (``safety.estimation``).

    ``method = "difference"``: the leader velocity from two successive frames and odometry
    (Sec. 3.2), optionally smoothed (``smoothing`` = weight of the previous estimate);
    ``"extrapolate"``: the two-frame velocity extrapolated by the change since the previous
    pair to the middle of the coming step (``2 w_k - w_{k-1}``, aware of the leader's
    acceleration; no smoothing);
    ``"kalman"``: a constant-velocity Kalman filter with odometry as the known input, leader
    acceleration noise ``accel_std`` (m/s^2) and pixel noise from ``[noise]``. A leader missed
    for at most ``coast_frames`` frames is carried forward by dead reckoning and still counts as
    tracked (rows of the shield); a longer gap drops it until it is seen again."""

    method: str = "difference"
    smoothing: float = 0.0
    accel_std: float = 2.0
    coast_frames: int = 5

    def __post_init__(self) -> None:
        check(
            self.method in ("difference", "kalman", "extrapolate"),
            "estimator.method",
            self.method,
            "'difference', 'kalman' or 'extrapolate'",
        )
        check(
            is_finite(self.smoothing) and 0 <= self.smoothing < 1,
            "estimator.smoothing",
            self.smoothing,
            "a weight in [0, 1)",
        )
        bounded(
            self.accel_std, "estimator.accel_std", 0, 1000, "> 0 (m/s^2)", "m/s^2", open_lo=True
        )
        check(
            is_int(self.coast_frames) and 0 <= self.coast_frames <= 1000,
            "estimator.coast_frames",
            self.coast_frames,
            "an integer in [0, 1000]",
        )
