"""Robot bodies: the gaps between them and what counts as a collision or a near miss.

Every robot's body is an upright cylinder of radius ``r_i`` (and a height, which only the
camera's occlusion test reads, ``visform_env.occlusion``) centred on its position. Two bodies
overlap (a collision) when the distance between their centres is below the sum of their radii;
the gap of a pair is

    g_ij = ||p_i - p_j|| - r_i - r_j        (< 0: the bodies overlap),

and a near miss is a pair within ``margin`` of touching, ``0 <= g_ij < margin`` (the collision
barrier's safety margin, ``[collision]``, ``visform.safety.collision``).
"""

from __future__ import annotations

import math

import numpy as np

from visform_env.jit import chunk_count, chunked, njit, prange


@njit
def gap_point(xi: float, yi: float, xj: float, yj: float, ri: float, rj: float) -> float:
    """``g_ij = ||p_i - p_j|| - r_i - r_j`` (m) of one pair (the module's relation)."""
    return math.hypot(xi - xj, yi - yj) - ri - rj


def pair_index(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``(i, j)`` of the ``n (n - 1) / 2`` unordered pairs ``i < j`` of ``n`` robots."""
    i, j = np.triu_indices(n, k=1)
    return i.astype(np.intp), j.astype(np.intp)


def pair_gaps(pos_world: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """``g_ij`` (m) of every pair ``i < j`` (``pair_index`` order): positions ``(..., R, 2)``
    (or poses ``(..., R, 3)``), radii ``(R,)``; shape ``(..., R (R - 1) / 2)``."""
    pos = np.asarray(pos_world, dtype=np.float64)[..., :2]
    radius = np.asarray(radius, dtype=np.float64)
    i, j = pair_index(pos.shape[-2])
    d = pos[..., i, :] - pos[..., j, :]
    return np.hypot(d[..., 0], d[..., 1]) - radius[i] - radius[j]


def robot_gaps(pos_world: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """``g_ij`` of every robot ``i`` to every other ``j``, ``(..., R, R)`` (``inf`` on the
    diagonal: no robot collides with itself)."""
    pos = np.asarray(pos_world, dtype=np.float64)[..., :2]
    radius = np.asarray(radius, dtype=np.float64)
    d = pos[..., :, None, :] - pos[..., None, :, :]
    gaps = np.hypot(d[..., 0], d[..., 1]) - radius[:, None] - radius[None, :]
    n = pos.shape[-2]
    gaps[..., np.arange(n), np.arange(n)] = np.inf
    return gaps


def first_overlap(pos_world: np.ndarray, radius: np.ndarray,
                  clearance: float = 0.0) -> tuple[int, int, float] | None:  # fmt: skip
    """The first pair ``(i, j, gap)`` of one configuration ``(R, 2)`` whose gap is below
    ``clearance`` (0: overlapping bodies), or None: what a scenario's checks name."""
    gaps = pair_gaps(pos_world, radius)
    bad = np.flatnonzero(gaps < clearance)
    if bad.size == 0:
        return None
    i, j = pair_index(np.asarray(pos_world).shape[-2])
    k = int(bad[0])
    return int(i[k]), int(j[k]), float(gaps[k])


def follower_separation(poses: np.ndarray, radius: np.ndarray,
                        followers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Each follower's least gap to any other robot ``(B, F)`` (m; ``inf`` alone) and how many
    robots its body overlaps ``(B, F)`` int64, from poses ``(B, R, 3)``: the env's per-step
    body metrics, one compiled pass (``robot_gaps`` would build ``(B, R, R)`` arrays every step:
    18 ms a step at B = 4096 with 10 robots, against the shielded step's ~40 ms)."""
    poses = np.ascontiguousarray(poses, dtype=np.float64)
    followers = np.ascontiguousarray(followers, dtype=np.int64)
    B = poses.shape[0]
    gap_min = np.empty((B, followers.shape[0]))
    overlaps = np.empty((B, followers.shape[0]), dtype=np.int64)
    _separation_kernel(poses, np.ascontiguousarray(radius, dtype=np.float64), followers,
                       gap_min, overlaps, chunk_count(B))  # fmt: skip
    return gap_min, overlaps


@chunked
def _separation_kernel(poses, radius, followers, gap_min, overlaps, nchunks):
    B, R = poses.shape[0], poses.shape[1]
    for chunk in prange(nchunks):
        for b in range(chunk * B // nchunks, (chunk + 1) * B // nchunks):
            for f in range(followers.shape[0]):
                i = followers[f]
                least, hits = np.inf, 0
                for j in range(R):
                    if j != i:
                        g = gap_point(poses[b, i, 0], poses[b, i, 1], poses[b, j, 0],
                                      poses[b, j, 1], radius[i], radius[j])  # fmt: skip
                        least = min(least, g)
                        hits += g < 0.0
                gap_min[b, f], overlaps[b, f] = least, hits


def separation_metrics(poses: np.ndarray, radius: np.ndarray, margin: float) -> dict[str, float]:
    """Over a trajectory of poses ``(T, R, 3)``: ``collisions`` (pair-steps with overlapping
    bodies), ``near_misses`` (pair-steps with a gap in ``[0, margin)``) and ``min_separation``
    (the least gap, m; inf for a single robot)."""
    gaps = pair_gaps(poses, radius)
    if gaps.size == 0:
        return {"collisions": 0, "near_misses": 0, "min_separation": float("inf")}
    return {
        "collisions": int(np.count_nonzero(gaps < 0.0)),
        "near_misses": int(np.count_nonzero((gaps >= 0.0) & (gaps < margin))),
        "min_separation": float(gaps.min()),
    }
