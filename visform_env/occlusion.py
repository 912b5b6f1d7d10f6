"""Occlusion: whether another robot's body hides a leader's feature point from a camera.

The geometry is three-dimensional. Every robot's body is an upright cylinder on the ground
(radius ``r_k``, height ``H_k``, ``[bodies]``); a follower's optical centre sits at
``camera_height`` above the ground at its position (the paper's camera has no mounting offset:
the optical axis is the heading through the robot's position, eq. 3), and a leader's feature
point at ``camera_height + feature_height`` above its position (``feature_height`` is the
paper's ``h``, the feature's height above the optical centre, eq. 6). The line of sight is the
segment

    P(s) = c + s (f - c),   Z(s) = z_c + s (z_f - z_c),   s in [0, 1],

from the camera (plane position ``c``, height ``z_c``) to the feature (``f``, ``z_f``). It passes
through body ``k`` (neither the follower's own nor the leader's) when some ``s`` in the
segment has ``|P(s) - q_k| < r_k`` and ``Z(s) < H_k``. The first condition holds on the
interval ``[s1, s2]`` between the roots of the quadratic ``|c - q_k + s (f - c)|^2 = r_k^2``
(clipped to ``[0, 1]``; a tangent line is not blocked), and ``Z`` is linear in ``s``, so the
second holds somewhere on that interval exactly when it holds at one of its ends: an exact
test, no sampling. A body taller than the feature point blocks whatever line crosses its
disc, so the planar test (a ray through a disc) is the limit of tall bodies.

``occluded_point`` is the scalar test; ``occluded_slots`` the kernel over copies, followers and
leader slots that the env's core calls; ``occluded`` its array form.
"""

from __future__ import annotations

import math

import numpy as np

from visform_env.jit import chunk_count, chunked, njit, prange


@njit
def occluded_point(cx, cy, cz, fx, fy, fz, qx, qy, radius, height) -> bool:
    """Whether the segment from ``(cx, cy, cz)`` to ``(fx, fy, fz)`` passes through the upright
    cylinder of ``radius`` and ``height`` standing on the ground at ``(qx, qy)``."""
    dx, dy = fx - cx, fy - cy
    ox, oy = cx - qx, cy - qy
    a = dx * dx + dy * dy
    if a <= 0.0:  # camera straight below the feature: the line misses every other disc
        return ox * ox + oy * oy < radius * radius and min(cz, fz) < height
    b = ox * dx + oy * dy
    c = ox * ox + oy * oy - radius * radius
    disc = b * b - a * c
    if disc <= 0.0:
        return False
    root = math.sqrt(disc)
    lo = max((-b - root) / a, 0.0)
    hi = min((-b + root) / a, 1.0)
    if not lo < hi:
        return False
    z_lo, z_hi = cz + lo * (fz - cz), cz + hi * (fz - cz)
    return min(z_lo, z_hi) < height


@chunked
def occluded_slots(poses, followers, slot_leaders, slot_mask, radius, height, camera_height,
                   feature_height, out, nchunks):  # fmt: skip
    """``out[b, f, s]``: follower ``f``'s line of sight to its leader in slot ``s`` passes
    through another robot's body (False in empty slots). ``poses`` ``(B, R, 3)``."""
    B, R = poses.shape[0], poses.shape[1]
    cz, fz = camera_height, camera_height + feature_height
    for chunk in prange(nchunks):
        for b in range(chunk * B // nchunks, (chunk + 1) * B // nchunks):
            for f in range(followers.shape[0]):
                i = followers[f]
                for s in range(2):
                    blocked = False
                    if slot_mask[f, s]:
                        j = slot_leaders[f, s]
                        for k in range(R):
                            if k == i or k == j:
                                continue
                            if occluded_point(poses[b, i, 0], poses[b, i, 1], cz, poses[b, j, 0],
                                              poses[b, j, 1], fz, poses[b, k, 0], poses[b, k, 1],
                                              radius[k], height[k]):  # fmt: skip
                                blocked = True
                                break
                    out[b, f, s] = blocked


def occluded(poses: np.ndarray, followers: np.ndarray, slot_leaders: np.ndarray,
             slot_mask: np.ndarray, radius: np.ndarray, height: np.ndarray,
             camera_height: float, feature_height: float) -> np.ndarray:  # fmt: skip
    """The array form of ``occluded_slots``: ``(B, F, 2)`` bool for poses ``(B, R, 3)``."""
    poses = np.ascontiguousarray(poses, dtype=np.float64)
    out = np.empty((poses.shape[0], len(followers), 2), dtype=np.bool_)
    occluded_slots(
        poses, np.asarray(followers, np.intp), np.asarray(slot_leaders, np.intp),
        np.asarray(slot_mask, np.bool_), np.asarray(radius, np.float64),
        np.asarray(height, np.float64), float(camera_height), float(feature_height), out,
        chunk_count(poses.shape[0]),
    )  # fmt: skip
    return out
