"""Monocular camera model, eqs. (3) to (6) of the paper.

The camera's optical axis is the follower's heading. A leader's feature point sits at a fixed
height ``h_f`` (``feature_height``) relative to the optical centre. Pixel coordinates are centred
on the image centre, so the image bounds are symmetric, ``|m| <= a``, ``|n| <= b``, as the
barrier of eq. (12) assumes (``a = -m_min = m_max``).

All functions are pure and broadcast over leading batch dimensions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# Depth below which a feature point counts as "on the camera": projecting it would overflow.
MIN_DEPTH = 1e-9


@dataclass(frozen=True)
class Intrinsics:
    """Focal lengths in pixels (eq. 5) and the half-extent of the image (eq. 11)."""

    a_m: float
    a_n: float
    a: float
    b: float
    feature_height: float

    @classmethod
    def from_fov(
        cls,
        width: int,
        height: int,
        fov_deg: float,
        feature_height: float,
        focal_scale: float = 1.0,
    ) -> Intrinsics:
        """Square pixels, horizontal half field of view ``fov_deg``: ``a / a_m = tan(fov)``."""
        a_m = (width / 2) / math.tan(math.radians(fov_deg)) * focal_scale
        return cls(a_m=a_m, a_n=a_m, a=width / 2, b=height / 2, feature_height=feature_height)

    @property
    def vertical_fov_deg(self) -> float:
        return math.degrees(math.atan(self.b / self.a_n))

    @property
    def min_depth(self) -> float:
        """Closest depth at which the feature point is still inside the image (``|n| <= b``)."""
        return self.a_n * self.feature_height / self.b


def rotate_world_to_body(vec_world: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """``R(theta)^T vec``: a world-frame vector expressed in the body frame (eq. 3)."""
    c, s = np.cos(theta), np.sin(theta)
    x, y = vec_world[..., 0], vec_world[..., 1]
    return np.stack((c * x + s * y, -s * x + c * y), axis=-1)


def relative_body(pose_follower: np.ndarray, pos_leader_world: np.ndarray) -> np.ndarray:
    """Leader position in the follower's body frame F_i, eq. (3).

    ``pose_follower`` is ``(..., 3)`` = (x, y, theta); ``pos_leader_world`` is ``(..., 2)``.
    """
    return rotate_world_to_body(pos_leader_world - pose_follower[..., :2], pose_follower[..., 2])


def project(rel_body: np.ndarray, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Centred pixel coordinates ``(m, n)`` of the feature point, eq. (6).

    Returns ``(pixel, in_front)``. Where the point is not in front of the camera
    (``x_F <= MIN_DEPTH``) the projection does not exist; ``pixel`` is then set to zero so that
    nothing downstream sees inf or NaN, and ``in_front`` is False.
    """
    x, y = rel_body[..., 0], rel_body[..., 1]
    in_front = x > MIN_DEPTH
    inv_x = 1.0 / np.where(in_front, x, 1.0)
    m = np.where(in_front, -intr.a_m * y * inv_x, 0.0)
    n = np.where(in_front, -intr.a_n * intr.feature_height * inv_x, 0.0)
    return np.stack((m, n), axis=-1), in_front


def backproject(pixel: np.ndarray, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Relative position in F_i from centred pixels, the inverse of eq. (6) (Sec. 3.2).

    ``x_F = -a_n h_f / n``, ``y_F = -m x_F / a_m``. Returns ``(rel_body, valid)``: only ``n < 0``
    can come from eq. (6) for a feature above the optical centre; elsewhere (an empty slot, a
    corrupted pixel) ``rel_body`` is zero and ``valid`` False.
    """
    n = pixel[..., 1]
    valid = n < 0
    x = np.where(valid, -intr.a_n * intr.feature_height / np.where(valid, n, -1.0), 0.0)
    return np.stack((x, -pixel[..., 0] * x / intr.a_m), axis=-1), valid


def in_image(pixel: np.ndarray, in_front: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Visibility: in front of the camera and inside the pixel bounds of eq. (11)."""
    return in_front & (np.abs(pixel[..., 0]) <= intr.a) & (np.abs(pixel[..., 1]) <= intr.b)


def pixel_jacobian(rel_body: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """``d(m, n)/d(x_F, y_F)`` of eq. (6), shape ``(..., 2, 2)``; valid for ``x_F > 0``."""
    x, y = rel_body[..., 0], rel_body[..., 1]
    inv_x = 1.0 / x
    J = np.zeros(rel_body.shape[:-1] + (2, 2))
    J[..., 0, 0] = intr.a_m * y * inv_x * inv_x
    J[..., 0, 1] = -intr.a_m * inv_x
    J[..., 1, 0] = intr.a_n * intr.feature_height * inv_x * inv_x
    return J
