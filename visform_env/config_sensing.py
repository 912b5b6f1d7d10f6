"""The scenario's sensing sections: ``[camera]``, ``[noise]``, ``[estimator]`` and ``[image]``.

Part of the schema of ``visform_env.config`` (which assembles ``ScenarioConfig``), validated in
the same way; degrees appear only here, at the user-facing edge.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from visform_env.camera import Intrinsics
from visform_env.checks import bounded, check, is_finite, is_int

if TYPE_CHECKING:  # pragma: no cover
    from visform_env.config import ScenarioConfig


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
    """How a follower tracks its leaders from its images (``visform.safety.estimation``).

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


#: OpenCV's predefined marker dictionaries (``cv2.aruco.DICT_*``): name -> (bits per side,
#: markers). Listed here so that a scenario is validated without importing OpenCV.
DICTIONARIES = {
    **{f"DICT_{n}X{n}_{k}": (n, k) for n in (4, 5, 6, 7) for k in (50, 100, 250, 1000)},
    "DICT_ARUCO_ORIGINAL": (5, 1024),
    "DICT_APRILTAG_16h5": (4, 30),
    "DICT_APRILTAG_25h9": (5, 35),
    "DICT_APRILTAG_36h10": (6, 2320),
    "DICT_APRILTAG_36h11": (6, 587),
    "DICT_ARUCO_MIP_36h12": (6, 250),
}
SENSING_MODES = ("projection", "detector")
OBSERVATION_MODES = ("pixels", "image")
COLORS = ("gray", "rgb")
#: Least image pixels per marker cell at the largest range for ``sensing = "detector"``
#: (docs/vision/detector_grid.md: on clean images OpenCV's ArUco detector read 92% of the
#: unhidden markers at 1.75 px a cell and all from 2.2 px, 69% at 1.4 px; blur needs 3.5 px)
MIN_CELL_PX = 2.0


@dataclass(frozen=True)
class ImageConfig:
    """Rendered camera images (``visform_env.camera_image``) and what reads them.

    The image is the ``[camera]``'s view sampled at ``width`` x ``height`` pixels: the same
    optical centre (``bodies.camera_height`` above the ground), heading, field of view and
    feature height as the pixel model, eqs. (3) to (6), so a pixel of the image is
    ``camera.width / width`` of the model's pixels across (``camera.height / height`` down).
    Every robot carries the marker ``id = its index`` of the OpenCV ``dictionary``, a square of
    side ``marker_size`` (m, the black border included) centred on its feature point and facing
    the viewer. ``sensing = "detector"`` feeds OpenCV's ArUco detector's marker centres to the
    tracker and the shield instead of the exact projection; ``observation = "image"`` gives each
    follower its newest image (uint8, channel first; ``noise.delay_frames`` delays only the
    coordinates) instead of the pixel coordinates. ``noise_std``
    (grey levels), ``blur_sigma`` (image pixels) and ``lighting`` (a brightness gain drawn
    uniformly in ``1 +- lighting`` each frame) degrade the image; ``supersample`` renders
    ``supersample^2`` rays a pixel (anti-aliasing). ``max_range`` (m) is the largest range at
    which the detector must read a marker (0: 1.5 x the largest desired distance).
    ``obs_width`` x ``obs_height`` is the size of the observed image when it differs from the
    detector's (0: the same; e.g. 84 x 84 observations beside a 640 x 480 detector image: the
    same camera rendered twice)."""

    sensing: str = "projection"
    observation: str = "pixels"
    width: int = 160
    height: int = 120
    color: str = "gray"
    dictionary: str = "DICT_4X4_50"
    marker_size: float = 0.3
    max_range: float = 0.0
    supersample: int = 1
    noise_std: float = 0.0
    blur_sigma: float = 0.0
    lighting: float = 0.0
    obs_width: int = 0
    obs_height: int = 0

    def __post_init__(self) -> None:
        check(self.sensing in SENSING_MODES, "image.sensing", self.sensing,
               "'projection' (the exact eq. 6) or 'detector' (ArUco on rendered images)")
        check(self.observation in OBSERVATION_MODES, "image.observation", self.observation,
               "'pixels' (the leaders' pixel coordinates) or 'image' (the camera image)")
        for name in ("width", "height"):
            v = getattr(self, name)
            check(is_int(v) and 16 <= v <= 2048, f"image.{name}", v,
                   "an integer in [16, 2048] (pixels)")  # fmt: skip
        for name in ("obs_width", "obs_height"):
            v = getattr(self, name)
            check(is_int(v) and (v == 0 or 16 <= v <= 2048), f"image.{name}", v,
                   "0 (the image's size) or an integer in [16, 2048] (pixels)")  # fmt: skip
        check((self.obs_width == 0) == (self.obs_height == 0), "image.obs_height",
               self.obs_height, "set with image.obs_width (both 0 or both sizes)")  # fmt: skip
        check(self.color in COLORS, "image.color", self.color, "'gray' or 'rgb'")
        check(
            self.dictionary in DICTIONARIES,
            "image.dictionary",
            self.dictionary,
            "an OpenCV ArUco dictionary: " + ", ".join(DICTIONARIES),
        )
        bounded(self.marker_size, "image.marker_size", 0, 10, "a side > 0 (m)", "m",
                 open_lo=True)  # fmt: skip
        bounded(self.max_range, "image.max_range", 0, 1000, "a range >= 0 (m; 0: automatic)",
                 "m")  # fmt: skip
        check(is_int(self.supersample) and 1 <= self.supersample <= 4, "image.supersample",
               self.supersample, "an integer in [1, 4]")  # fmt: skip
        bounded(self.noise_std, "image.noise_std", 0, 255, "a standard deviation >= 0 (grey "
                 "levels)", "grey levels")  # fmt: skip
        bounded(self.blur_sigma, "image.blur_sigma", 0, 20, "a Gaussian sigma >= 0 (pixels)",
                 "pixels")  # fmt: skip
        check(is_finite(self.lighting) and 0 <= self.lighting < 1, "image.lighting",
               self.lighting, "a gain range in [0, 1)")  # fmt: skip

    @property
    def channels(self) -> int:
        return 1 if self.color == "gray" else 3

    @property
    def rendered(self) -> bool:
        """Whether the env renders images at all (the detector or image observations)."""
        return self.sensing == "detector" or self.observation == "image"

    @property
    def half_extent(self) -> float:
        """Half the side (m) of the marker's square with its one-cell white margin."""
        return 0.5 * self.marker_size * (self.cells + 2) / self.cells

    @property
    def cells(self) -> int:
        """Cells across a marker: its bits and the one-cell black border on each side."""
        return DICTIONARIES[self.dictionary][0] + 2


def image_range(config: ScenarioConfig) -> float:
    """``image.max_range``, or 1.5 x the largest desired distance when it is 0 (m)."""
    img = config.image
    if img.max_range > 0:
        return img.max_range
    return 1.5 * max(config.formation_graph.distances)


def check_image(config: ScenarioConfig) -> None:
    """``[image]`` against the rest of the scenario, before any step: enough markers in the
    dictionary for the robots; with the detector, a marker at least ``MIN_CELL_PX`` image
    pixels a cell at the largest range, clear of the bodies' tops, and no ``[noise]`` on top
    of the image's own (the detector's errors are the camera's)."""
    img = config.image
    if not img.rendered:
        return
    robots = len(config.formation_graph.names)
    size = DICTIONARIES[img.dictionary][1]
    check(robots <= size, "image.dictionary", img.dictionary,
           f"a dictionary of at least {robots} markers (one a robot; it has {size})")  # fmt: skip
    if img.sensing != "detector":
        return
    intr = config.camera.intrinsics()
    rng = image_range(config)
    # image pixels the marker's side covers at the largest range, across and down
    side = img.marker_size / rng * min(intr.a_m * img.width / config.camera.width,
                                       intr.a_n * img.height / config.camera.height)  # fmt: skip
    need = MIN_CELL_PX * img.cells
    if side < need:
        scale = math.ceil(need / side * img.width)
        check(False, "image.width", img.width,
               f"an image large enough to read a {img.marker_size:g} m marker at "
               f"{rng:.2f} m (the largest range): it covers {side:.1f} px there, at least "
               f"{need:.0f} px ({MIN_CELL_PX:g} a cell) needed; width >= {scale} or a larger "
               "image.marker_size")  # fmt: skip
    bottom = config.bodies.camera_height + intr.feature_height - img.half_extent
    tallest = float(config.bodies.arrays(config.formation_graph.names)[1].max())
    check(bottom > tallest, "image.marker_size", img.marker_size,
           f"a marker (with its white margin) clear of the bodies' tops: it reaches down to "
           f"{bottom:.2f} m, the tallest body is {tallest:.2f} m (bodies.height)")  # fmt: skip
    for name in ("pixel_std", "dropout"):
        check(getattr(config.noise, name) == 0, f"noise.{name}", getattr(config.noise, name),
               "0 with image.sensing = 'detector' (the image's noise is image.noise_std)")
    check(not config.noise.round_pixels, "noise.round_pixels", True,
           "false with image.sensing = 'detector' (detections are sub-pixel already)")  # fmt: skip
