"""The rows of the CBF-QP, eq. (13), on the pixel-space visibility barrier of eq. (12).

The barrier itself, ``h = 1 - (m / a)^k - (n / b)^k``, is a property of the image and lives in
``visform_env.image`` (the env reports it as ground truth); it is re-exported here. ``h``
depends on the state only through the pixel coordinates, so a follower evaluates it from its
own image; its gradient with respect to the relative position ``r = rel_body`` follows by the
chain rule through eq. (6).

With the relative kinematics ``r' = M(r) u + w`` (docs/design.md), eq. (13) reads

    grad_r h . M(r) u  >=  -alpha(h) - grad_r h . w        (L_f h = 0, L_G h = grad_r h . M(r))

``continuous_row`` builds that row with ``alpha(h) = gamma (h - margin)``. ``discrete_row``
builds the discrete-time condition ``h(r_{k+1}) >= eps + (1 - gamma dt)(h(r_k) - eps)`` on the
exact one-step prediction, linearised in ``u`` around a point ``u0`` (see
``visform.safety.filter``).

Each relation is one scalar function compiled with numba (``*_point``); the array functions
apply it over any leading batch dimensions.
"""

from __future__ import annotations

import math

import numpy as np

from visform_env.camera import MIN_DEPTH, Intrinsics, pixel_jacobian_point, project_point
from visform_env.dynamics import flat_batch, predict_jacobian_terms, predict_terms, step_terms
from visform_env.image import (  # noqa: F401  (re-exported: the barrier's users import it here)
    BARRIER_FLOOR,
    barrier,
    barrier_point,
    describe_barrier,
    ipow,
    true_barrier,
    true_barrier_point,
    validate_k,
)
from visform_env.jit import njit

# --------------------------------------------------------------------------- scalar relations


@njit
def barrier_grad_pixel_point(m: float, n: float, a: float, b: float, k: int):
    """``dh/d(m, n)``."""
    return -k / a * ipow(m / a, k - 1), -k / b * ipow(n / b, k - 1)


@njit
def barrier_grad_point(
    x: float, y: float, a_m: float, a_n: float, hf: float, a: float, b: float, k: int
):
    """``(h, dh/dx, dh/dy)`` at ``r = (x, y)`` in F_i: eq. (12) through eq. (6). Behind the
    camera plane neither exists: ``(BARRIER_FLOOR, 0, 0)``."""
    m, n, in_front = project_point(x, y, a_m, a_n, hf)
    if not in_front:
        return BARRIER_FLOOR, 0.0, 0.0
    gm, gn = barrier_grad_pixel_point(m, n, a, b, k)
    dm_dx, dm_dy, dn_dx = pixel_jacobian_point(x, y, a_m, a_n, hf)
    return barrier_point(m, n, a, b, k), gm * dm_dx + gn * dn_dx, gm * dm_dy


@njit
def continuous_row_point(x, y, wx, wy, a_m, a_n, hf, a, b, k, gamma, margin):
    """eq. (13) with ``alpha(h) = gamma (h - margin)``: ``(A0, A1, b, h)`` of ``A u >= b``.

    ``A = L_G h = grad_r h . M(r)``, ``M = [[-1, y], [0, -x]]``; ``b = -alpha(h) - dh/dt`` with
    ``dh/dt = grad_r h . w``, the leader's contribution.
    """
    h, gx, gy = barrier_grad_point(x, y, a_m, a_n, hf, a, b, k)
    return -gx, gx * y - gy * x, -gamma * (h - margin) - (gx * wx + gy * wy), h


@njit
def discrete_target_point(h: float, gamma: float, dt: float, margin: float) -> float:
    """Lower bound on ``h(r_{k+1})``: ``max(0, eps + (1 - gamma dt)(h - eps))``, gamma dt capped
    at 1. From ``h >= 0`` the discrete condition alone keeps ``h(r_{k+1}) >= 0``; from a leader
    already outside (``h < -eps gamma dt / (1 - gamma dt)``: a relaxed step before, a leader
    reacquired beyond the border) it would let ``h`` stay negative on a step the QP solves,
    which the shield's promise (h >= 0 after every feasible step with a row,
    ``visform.safety.filter``) forbids: the bound is then 0, and a step that cannot reach it is
    RELAXED (issue 17)."""
    lam = max(0.0, 1.0 - gamma * dt)
    return max(0.0, margin + lam * (h - margin))


#: The displacement term's cap: ``h <= 1`` and the target is ``>= 0``, so a tightening above 1
#: already fails the condition; capped, it keeps the QP's numbers finite (a disc reaching
#: behind the camera, ``disc_gradient_bound`` = inf).
TIGHTENING_CAP = 2.0


@njit(inline="always")
def disc_gradient_bound(px, py, e, a_m, a_n, hf, a, b, k):
    """An upper bound on ``|grad_r h|`` over the disc of radius ``e`` around ``(px, py)``, for
    the pinhole camera of eq. (6) and the barrier of eq. (12); ``inf`` if the disc reaches
    ``x <= MIN_DEPTH`` (no projection there).

    Derivation. With ``m = -a_m y / x`` and ``n = -a_n h_f / x``, ``dm/dx = -m / x``,
    ``dn/dx = -n / x``, ``dm/dy = -a_m / x`` and ``dn/dy = 0``, so

        dh/dx = (k / x) ((m/a)^k + (n/b)^k),      dh/dy = (k a_m / (a x)) (m/a)^(k-1)

    (k even: both terms of ``dh/dx`` are >= 0, no cancellation to lose). On the disc
    ``x >= x0 = px - e`` and ``|y| <= |py| + e``, so ``|m| <= M = a_m (|py| + e) / x0`` and
    ``|n| <= N = a_n h_f / x0``, and each partial is at most its value at those bounds:
    ``|dh/dx| <= k ((M/a)^k + (N/b)^k) / x0``, ``|dh/dy| <= k a_m (M/a)^(k-1) / (a x0)``;
    ``|grad h|`` is at most their hypotenuse. By the mean value theorem on the segment from
    ``p`` to any ``p + d``, ``|d| <= e`` (inside the disc, which is convex),
    ``h(p + d) >= h(p) - e * disc_gradient_bound(p, e)``: a bound, not a first-order
    estimate."""
    x0 = px - e
    if not x0 > MIN_DEPTH:
        return math.inf
    M = a_m * (abs(py) + e) / x0 / a
    N = a_n * hf / x0 / b
    gx = k * (ipow(M, k) + ipow(N, k)) / x0
    gy = k * a_m * ipow(M, k - 1) / (a * x0)
    return math.hypot(gx, gy)


#: Arcs into which ``disc_barrier_floor`` splits the quarter circle where ``h`` is least.
DISC_ARCS = 8
# each arc's bounding corner: the cosine of its first angle (the least depth) and the sine of
# its last (the largest lateral offset), ``theta_i = (pi / 2) i / DISC_ARCS``
_ARC_COS = tuple(math.cos(0.5 * math.pi * i / DISC_ARCS) for i in range(DISC_ARCS))
_ARC_SIN = tuple(math.sin(0.5 * math.pi * (i + 1) / DISC_ARCS) for i in range(DISC_ARCS))


@njit(inline="always")
def disc_barrier_floor(px, py, e, a_m, a_n, hf, a, b, k):
    """A lower bound on ``h`` over the disc of radius ``e`` around ``(px, py)``, for the pinhole
    camera of eq. (6) and the barrier of eq. (12); ``-inf`` if the disc reaches
    ``x <= MIN_DEPTH`` (no projection there).

    Derivation. With ``m = -a_m y / x`` and ``n = -a_n h_f / x`` (``k`` even),
    ``1 - h = f(x, |y|) = (a_m |y| / (a x))^k + (a_n h_f / (b x))^k``, which for ``x > 0``
    falls as ``x`` grows and rises with ``|y|``. So on the disc ``f`` is largest on the arc
    ``x = px - e cos(theta)``, ``|y| = |py| + e sin(theta)``, ``theta in [0, pi/2]`` (any
    point of the disc is dominated by the arc's point at its height moved to the disc's left
    edge, then mirrored to the side of ``py``). Split into ``DISC_ARCS`` equal arcs
    ``[theta_i, theta_i+1]``: on each, ``x >= px - e cos(theta_i)`` and ``|y| <= |py| +
    e sin(theta_i+1)``, so ``f`` is at most its value at that corner, and ``h`` at least
    ``1 -`` the largest corner value: a bound for every displacement up to ``e``, within one
    arc's box of the exact minimum (3,000 discs sampled over the image at radii up to 0.4 of
    the range, ``paper_triangle``'s camera: ``h``'s drop to this floor overstates the exact
    drop by a median 10%, at most 39%, where ``e disc_gradient_bound`` overstates it a median
    2.4x; ``barrier_tightening`` takes the smaller of the two)."""
    if not px - e > MIN_DEPTH:
        return -math.inf
    ay = abs(py)
    worst = 0.0
    for i in range(DISC_ARCS):
        x = px - e * _ARC_COS[i]
        worst = max(worst, ipow(a_m * (ay + e * _ARC_SIN[i]) / (a * x), k)
                    + ipow(a_n * hf / (b * x), k))  # fmt: skip
    return 1.0 - worst


@njit(inline="always")
def displacement_drop(h, px, py, e, a_m, a_n, hf, a, b, k):
    """How far the barrier, ``h`` at ``(px, py)``, may fall when the point moves by up to ``e``
    (m): ``min(e G, h - h_min, TIGHTENING_CAP)``, ``G = disc_gradient_bound``, ``h_min =
    disc_barrier_floor`` (both hold for every such move; the smaller is the closer); 0 for
    ``e <= 0``."""
    if not e > 0.0:
        return 0.0
    drop = min(e * disc_gradient_bound(px, py, e, a_m, a_n, hf, a, b, k),
               h - disc_barrier_floor(px, py, e, a_m, a_n, hf, a, b, k))  # fmt: skip
    return min(drop, TIGHTENING_CAP)


@njit(inline="always")
def discrete_row_terms(x, y, wx, wy, v0, w0, target, a_m, a_n, hf, a, b, k, dt, P,
                       displacement, robust, T):  # fmt: skip
    """``discrete_row_point`` with the step's ``step_terms(v0, w0, dt)`` ``T`` precomputed and a
    bound ``displacement`` (m) on an unpredictable displacement of the leader
    (``barrier_tightening``)."""
    nx, ny, j00, j01, j10, j11 = predict_jacobian_terms(x, y, wx, wy, dt, T)
    h, gx, gy = barrier_grad_point(nx, ny, a_m, a_n, hf, a, b, k)
    A0, A1 = gx * j00 + gy * j10, gx * j01 + gy * j11
    rhs = A0 * v0 + A1 * w0 - (h - target)
    if robust > 0.0 or displacement > 0.0:
        rhs += barrier_tightening(h, gx, gy, T.cos_phi, T.sin_phi, dt, P, robust,
                                  displacement, nx, ny, a_m, a_n, hf, a, b, k)  # fmt: skip
    return A0, A1, rhs, h


@njit
def discrete_row_point(x, y, wx, wy, v0, w0, target, a_m, a_n, hf, a, b, k, dt, P, robust):
    """Discrete-time CBF row linearised at ``u0 = (v0, w0)``: ``(A0, A1, b, h_pred)``.

    ``g(u) = h(predict(r, w, u)) - target >= 0`` is linearised as ``g(u0) + dg/du (u - u0) >= 0``,
    i.e. ``A u >= b``, ``A = dg/du(u0)``, ``b = A u0 - g(u0)``; ``h_pred`` is ``h`` predicted for
    ``u0``. With the covariance ``P`` (4x4) of ``(r, w)`` and ``robust > 0`` the row is tightened
    by ``robust`` standard deviations of the predicted barrier, ``sqrt(g_h . Sigma_r+ . g_h)``:
    a robust CBF against the follower's own estimation error.
    """
    return discrete_row_terms(x, y, wx, wy, v0, w0, target, a_m, a_n, hf, a, b, k, dt, P, 0.0,
                              robust, step_terms(v0, w0, dt))  # fmt: skip


@njit(inline="always")
def barrier_tightening(h, gx, gy, c, s, dt, P, robust, displacement, nx, ny, a_m, a_n, hf, a,
                       b, k) -> float:  # fmt: skip
    """How much the discrete condition is tightened at the prediction ``(nx, ny)`` (where the
    barrier is ``h``): ``robust sqrt(g.Sigma_r+.g) + min(e G, h - h_min, TIGHTENING_CAP)``,
    ``e = displacement``, ``G = disc_gradient_bound(nx, ny, e)``, ``h_min =
    disc_barrier_floor(nx, ny, e)``.

    ``Sigma_r+ = F[:2] P F[:2]^T`` is the covariance of the predicted position from the
    covariance ``P`` (4x4) of ``(r, w)`` (``visform_env.dynamics.fill_transition``; ``c, s`` are
    the cosine and sine of the turn) and ``g`` the barrier's gradient at the prediction: the
    first term is ``robust`` standard deviations of the predicted barrier (a robust CBF
    against the follower's own estimation error, first order in it; docs/contract.md states
    the probability it stands for). The second bounds what a displacement of the leader by up
    to ``e`` that no camera predicts (the contract's bound, ``filter_kernels.
    unseen_displacement``) can do to ``h``: ``e`` times the bound on ``|grad h|`` over the
    disc of radius ``e`` around the prediction, or the drop of ``h`` to its floor over that disc,
    whichever is smaller: both hold for every such displacement (the first-order ``1.5 e |g|``
    they replace did not: issue 23), the floor is much the closer for large ``e`` (a following
    leader under delay: ``e`` 0.38 m at 1.4 m range, where ``e G`` was 0.110 and the exact drop
    0.029) and the gradient bound for small ``e`` (it is first-order exact as ``e -> 0``).
    The two terms add: the displacement is a worst case, the noise the probabilistic part."""
    e, f = gx * c - gy * s, gx * s + gy * c  # g . F[:2] = (e, f, e dt, f dt)
    fx = (e, f, e * dt, f * dt)
    var = 0.0
    for i in range(4):
        for j in range(4):
            var += fx[i] * P[i, j] * fx[j]
    out = robust * math.sqrt(max(var, 0.0))
    return out + displacement_drop(h, nx, ny, displacement, a_m, a_n, hf, a, b, k)


@njit(inline="always")
def discrete_condition_terms(x, y, wx, wy, target, a_m, a_n, hf, a, b, k, dt, P,
                             displacement, robust, T):  # fmt: skip
    """The exact discrete-time condition for the step ``T`` (``step_terms``), not linearised:
    ``(h(r+) - target - tightening, h(r+))``."""
    nx, ny = predict_terms(x, y, wx, wy, dt, T)
    h, gx, gy = barrier_grad_point(nx, ny, a_m, a_n, hf, a, b, k)
    g = h - target
    if robust > 0.0 or displacement > 0.0:
        g -= barrier_tightening(h, gx, gy, T.cos_phi, T.sin_phi, dt, P, robust, displacement,
                                nx, ny, a_m, a_n, hf, a, b, k)  # fmt: skip
    return g, h


# --------------------------------------------------------------------------- array functions


@njit
def _grad_pixel_many(p, a, b, k, out):
    for i in range(p.shape[0]):
        out[i, 0], out[i, 1] = barrier_grad_pixel_point(p[i, 0], p[i, 1], a, b, k)


@njit
def _barrier_grad_many(r, cam, k, h, g):
    a_m, a_n, hf, a, b = cam.a_m, cam.a_n, cam.feature_height, cam.a, cam.b
    for i in range(r.shape[0]):
        h[i], g[i, 0], g[i, 1] = barrier_grad_point(r[i, 0], r[i, 1], a_m, a_n, hf, a, b, k)


@njit
def _continuous_many(r, w, cam, k, gamma, margin, A, rhs, h):
    a_m, a_n, hf, a, b = cam.a_m, cam.a_n, cam.feature_height, cam.a, cam.b
    for i in range(r.shape[0]):
        A[i, 0], A[i, 1], rhs[i], h[i] = continuous_row_point(
            r[i, 0], r[i, 1], w[i, 0], w[i, 1], a_m, a_n, hf, a, b, k, gamma, margin
        )


@njit
def _discrete_many(r, w, u0, tgt, cam, k, dt, P, robust, A, rhs, h):
    a_m, a_n, hf, a, b = cam.a_m, cam.a_n, cam.feature_height, cam.a, cam.b
    for i in range(r.shape[0]):
        A[i, 0], A[i, 1], rhs[i], h[i] = discrete_row_point(
            r[i, 0],
            r[i, 1],
            w[i, 0],
            w[i, 1],
            u0[i, 0],
            u0[i, 1],
            tgt[i],
            a_m,
            a_n,
            hf,
            a,
            b,
            k,
            dt,
            P[i],
            robust,
        )


def barrier_grad_pixel(pixel: np.ndarray, a: float, b: float, k: int) -> np.ndarray:
    """``dh/d(m, n)``, shape ``(..., 2)``."""
    (p,), lead = flat_batch(pixel, last=((2,),))
    out = np.empty_like(p)
    _grad_pixel_many(p, float(a), float(b), validate_k(k), out)
    return out.reshape(lead + (2,))


def barrier_and_grad(
    rel_body: np.ndarray, intr: Intrinsics, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """``h(r)`` and ``grad_r h``, ``(...,)`` and ``(..., 2)``, for ``x_F > 0``."""
    (r,), lead = flat_batch(rel_body, last=((2,),))
    h, g = np.empty(r.shape[0]), np.empty_like(r)
    _barrier_grad_many(r, intr.params, validate_k(k), h, g)
    return h.reshape(lead), g.reshape(lead + (2,))


def continuous_row(
    rel_body: np.ndarray,
    vel_leader_body: np.ndarray,
    intr: Intrinsics,
    k: int,
    gamma: float,
    margin: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Row ``A u >= b`` of eq. (13) with ``alpha(h) = gamma (h - margin)``; returns ``(A, b, h)``.

    ``A = L_G h = grad_r h . M(r)`` ``(..., 2)``; ``b = -gamma (h - margin) - dh/dt`` with
    ``dh/dt = grad_r h . w`` the leader's contribution.
    """
    (r, w), lead = flat_batch(rel_body, vel_leader_body, last=((2,), (2,)))
    A, rhs, h = np.empty_like(r), np.empty(r.shape[0]), np.empty(r.shape[0])
    _continuous_many(r, w, intr.params, validate_k(k), float(gamma), float(margin), A, rhs, h)
    return A.reshape(lead + (2,)), rhs.reshape(lead), h.reshape(lead)


def discrete_target(h: np.ndarray, gamma: float, dt: float, margin: float) -> np.ndarray:
    """``discrete_target_point`` over arrays: ``max(0, eps + (1 - gamma dt)(h - eps))``."""
    lam = max(0.0, 1.0 - gamma * dt)
    return np.maximum(0.0, margin + lam * (np.asarray(h, dtype=np.float64) - margin))


def discrete_row(
    rel_body: np.ndarray,
    vel_leader_body: np.ndarray,
    u0: np.ndarray,
    target: np.ndarray,
    intr: Intrinsics,
    k: int,
    dt: float,
    cov: np.ndarray | None = None,
    robust: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Discrete-time CBF row linearised at ``u0``; returns ``(A, b, h_pred)``.

    ``g(u) = h(predict_relative(r, w, u, dt)) - target >= 0`` is linearised as
    ``g(u0) + dg/du(u0) (u - u0) >= 0``, i.e. ``A u >= b`` with ``A = dg/du(u0)`` and
    ``b = A u0 - g(u0)``. ``h_pred`` is ``h`` at the prediction for ``u0``.

    With the covariance ``cov`` ``(..., 4, 4)`` of ``(r, w)`` the row is tightened by ``robust``
    standard deviations of the predicted barrier: a robust CBF against estimation error.
    """
    if cov is None:
        cov, robust = np.zeros((4, 4)), 0.0
    (r, w, u, tgt, P), lead = flat_batch(
        rel_body, vel_leader_body, u0, target, cov, last=((2,), (2,), (2,), (), (4, 4))
    )
    A, rhs, h = np.empty_like(r), np.empty(r.shape[0]), np.empty(r.shape[0])
    _discrete_many(
        r, w, u, tgt, intr.params, validate_k(k), float(dt), P, float(robust), A, rhs, h
    )
    return A.reshape(lead + (2,)), rhs.reshape(lead), h.reshape(lead)
