"""The pixel-space barrier, eq. (12), and the CBF rows built on it (eq. 13, and the discrete-time
condition of visform.safety.filter): values and gradients against independent formulas and central
finite differences, the floored "true" barrier, k validation."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from visform.safety.barrier import (
    BARRIER_FLOOR,
    barrier,
    barrier_and_grad,
    barrier_grad_pixel,
    continuous_row,
    discrete_row,
    discrete_target,
    true_barrier,
    validate_k,
)
from visform_env.camera import MIN_DEPTH, Intrinsics
from visform_env.config import CameraConfig
from visform_env.dynamics import predict_relative

ROOT = Path(__file__).resolve().parents[1]
SETTINGS = settings(max_examples=60, deadline=None, database=None)

#: the default camera, and a non-square one so that a_m / a_n or a / b mix-ups show
INTR_DEFAULT = CameraConfig().intrinsics()
INTR_SKEW = Intrinsics(a_m=300.0, a_n=250.0, a=320.0, b=200.0, feature_height=0.4)
INTRS = {"default": INTR_DEFAULT, "skew": INTR_SKEW}

ks = st.sampled_from([2, 4, 6, 8, 16])


def h_ref(r: np.ndarray, intr: Intrinsics, k: int) -> float:
    """eq. (12) through eq. (6), written out independently for one point with x_F > 0."""
    x, y = float(r[0]), float(r[1])
    m = -intr.a_m * y / x
    n = -intr.a_n * intr.feature_height / x
    return 1.0 - (m / intr.a) ** k - (n / intr.b) ** k


def point_from_ratios(rm: float, rn: float, intr: Intrinsics) -> np.ndarray:
    """The relative position whose pixel ratios are (m/a, n/b); rn < 0 (feature above)."""
    x = intr.a_n * intr.feature_height / (-rn * intr.b)
    y = -rm * intr.a * x / intr.a_m
    return np.array([x, y])


def fd_grad(f, r: np.ndarray, rel_step: float = 1e-6) -> np.ndarray:
    """Central finite differences of a scalar function of a small vector."""
    r = np.asarray(r, dtype=float)
    g = np.zeros_like(r)
    for i in range(r.size):
        e = np.zeros_like(r)
        e[i] = rel_step * max(1.0, abs(r[i]))
        g[i] = (f(r + e) - f(r - e)) / (2 * e[i])
    return g


def assert_close_vec(got, want, rtol=1e-5, atol=1e-9):
    """Relative to the largest component; ``atol`` covers the finite differences' rounding
    where the function is flat (|h| ~ 1 over a step ~ 1e-6 leaves ~1e-10)."""
    got, want = np.asarray(got, float), np.asarray(want, float)
    scale = float(np.max(np.abs(want)))
    np.testing.assert_allclose(got, want, rtol=rtol, atol=rtol * scale + atol)


# --------------------------------------------------------------------------- imports


@pytest.mark.slow
@pytest.mark.parametrize("module", ["visform.safety.barrier", "visform.safety.shield"])
def test_safety_modules_import_first(module):
    """visform.safety.barrier uses visform_env's maths and visform_env's env uses
    visform.safety.barrier: either package must be importable first (a fresh interpreter)."""
    proc = subprocess.run(
        [sys.executable, "-c", f"import {module}"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr[-800:]


# --------------------------------------------------------------------------- eq. (12)


@SETTINGS
@given(
    rm=st.floats(-1.5, 1.5),
    rn=st.floats(-1.5, -0.05),
    k=ks,
    cam=st.sampled_from(sorted(INTRS)),
)
def test_barrier_value_matches_eq12(rm, rn, k, cam):
    intr = INTRS[cam]
    r = point_from_ratios(rm, rn, intr)
    h, _ = barrier_and_grad(r, intr, k)
    assert h == pytest.approx(h_ref(r, intr, k), rel=1e-12, abs=1e-12)
    assert h == pytest.approx(1.0 - rm**k - rn**k, rel=1e-9, abs=1e-9)
    # the pixel form agrees
    pixel = np.array([rm * intr.a, rn * intr.b])
    assert barrier(pixel, intr.a, intr.b, k) == pytest.approx(h, rel=1e-9, abs=1e-9)


@SETTINGS
@given(
    rm=st.floats(-1.3, 1.3),
    rn=st.floats(-1.3, -0.05),
    k=ks,
    cam=st.sampled_from(sorted(INTRS)),
)
def test_barrier_grad_matches_finite_differences(rm, rn, k, cam):
    intr = INTRS[cam]
    r = point_from_ratios(rm, rn, intr)
    _, grad = barrier_and_grad(r, intr, k)
    assert_close_vec(grad, fd_grad(lambda q: h_ref(q, intr, k), r))


@SETTINGS
@given(
    side=st.sampled_from([-1.0, 1.0]),
    frac=st.floats(0.985, 0.995),
    rn=st.floats(-0.9, -0.1),
    k=ks,
    cam=st.sampled_from(sorted(INTRS)),
)
def test_barrier_grad_near_image_border(side, frac, rn, k, cam):
    """|m/a| ~ 0.99: the gradient is steep and must still be exact."""
    intr = INTRS[cam]
    r = point_from_ratios(side * frac, rn, intr)
    h, grad = barrier_and_grad(r, intr, k)
    assert h == pytest.approx(h_ref(r, intr, k), rel=1e-12, abs=1e-12)
    assert_close_vec(grad, fd_grad(lambda q: h_ref(q, intr, k), r))
    # moving the leader further to the image side lowers h
    assert np.sign(grad[1]) == side


@SETTINGS
@given(
    depth=st.floats(1.0, 1.02),
    rm=st.floats(-0.9, 0.9),
    k=ks,
    cam=st.sampled_from(sorted(INTRS)),
)
def test_barrier_grad_leader_close_to_camera(depth, rm, k, cam):
    """x_F near intr.min_depth, where the feature reaches the image's top edge (|n| = b)."""
    intr = INTRS[cam]
    x = depth * intr.min_depth
    r = np.array([x, -rm * intr.a * x / intr.a_m])
    h, grad = barrier_and_grad(r, intr, k)
    assert h == pytest.approx(h_ref(r, intr, k), rel=1e-12, abs=1e-12)
    assert_close_vec(grad, fd_grad(lambda q: h_ref(q, intr, k), r, rel_step=1e-7))
    assert grad[0] > 0  # backing away from the camera raises h


def test_min_depth_is_the_top_edge():
    for intr in INTRS.values():
        r = np.array([intr.min_depth, 0.0])
        h, _ = barrier_and_grad(r, intr, 2)
        assert h == pytest.approx(0.0, abs=1e-12)


@SETTINGS
@given(
    m=st.floats(-400.0, 400.0),
    n=st.floats(-400.0, 400.0),
    k=ks,
    cam=st.sampled_from(sorted(INTRS)),
)
def test_barrier_grad_pixel_matches_finite_differences(m, n, k, cam):
    intr = INTRS[cam]
    p = np.array([m, n])
    g = barrier_grad_pixel(p, intr.a, intr.b, k)

    def f(q):
        return float(barrier(q, intr.a, intr.b, k))

    assert_close_vec(g, fd_grad(f, p))


def test_barrier_broadcasts_over_batch_dims():
    rng = np.random.default_rng(0)
    ratios = rng.uniform([-0.9, -0.9], [0.9, -0.1], size=(3, 4, 2))
    r = np.stack([point_from_ratios(a, b, INTR_SKEW) for a, b in ratios.reshape(-1, 2)]).reshape(
        3, 4, 2
    )
    h, g = barrier_and_grad(r, INTR_SKEW, 4)
    assert h.shape == (3, 4) and g.shape == (3, 4, 2)
    h1, g1 = barrier_and_grad(r[1, 2], INTR_SKEW, 4)
    assert h[1, 2] == h1 and np.array_equal(g[1, 2], g1)


# --------------------------------------------------------------------------- true barrier


@pytest.mark.parametrize("k", [2, 4, 64])
def test_true_barrier_floors_behind_and_on_the_camera(k):
    r = np.array([[-1.0, 0.3], [0.0, 0.0], [0.0, 5.0], [-1e-300, 0.0], [MIN_DEPTH, 1.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        h = true_barrier(r, INTR_DEFAULT, k)
    assert np.all(h == BARRIER_FLOOR)


@pytest.mark.parametrize("k", [4, 6, 64])
@pytest.mark.parametrize("x", [1e-8, 1e-6, 1e-3, 0.05])
def test_true_barrier_tiny_depth_is_the_floor_without_warnings(k, x):
    r = np.array([[x, 0.0], [x, 1e3], [x, -1e-3]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        h = true_barrier(r, INTR_DEFAULT, k)
    assert np.all(np.isfinite(h))
    assert np.all(h == BARRIER_FLOOR)


def test_true_barrier_k2_far_outside_is_the_floor():
    h = true_barrier(np.array([1e-8, 0.0]), INTR_DEFAULT, 2)
    assert h == BARRIER_FLOOR


@pytest.mark.parametrize("k", [400, 1000])
def test_true_barrier_huge_k_never_overflows(k):
    r = np.array([[1e-8, 0.0], [0.1, 0.0], [3.0, 0.1], [3.0, -50.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        h = true_barrier(r, INTR_DEFAULT, k)
    assert np.all(np.isfinite(h))
    assert h[0] == BARRIER_FLOOR and h[1] == BARRIER_FLOOR and h[3] == BARRIER_FLOOR
    assert h[2] == pytest.approx(1.0)


@SETTINGS
@given(rm=st.floats(-3.0, 3.0), rn=st.floats(-3.0, -0.01), k=st.sampled_from([4, 6, 8, 16]))
def test_true_barrier_is_eq12_floored(rm, rn, k):
    r = point_from_ratios(rm, rn, INTR_DEFAULT)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        h = true_barrier(r, INTR_DEFAULT, k)
    assert h == pytest.approx(max(h_ref(r, INTR_DEFAULT, k), BARRIER_FLOOR), rel=1e-9, abs=1e-9)


# --------------------------------------------------------------------------- k


@pytest.mark.parametrize("k", [2, 4, 64, np.int64(6)])
def test_validate_k_accepts_even_integers(k):
    out = validate_k(k)
    assert out == int(k) and type(out) is int


@pytest.mark.parametrize("k", [3, 1, 0, -2, -4, True, False, 4.0, 2.5, "4", None])
def test_validate_k_rejects(k):
    with pytest.raises(ValueError, match="k"):
        validate_k(k)


# --------------------------------------------------------------------------- rows


def relative_rate_fd(
    r: np.ndarray, w: np.ndarray, u: np.ndarray, intr: Intrinsics, k: int, eps: float = 1e-6
) -> float:
    """dh/dt along the true relative motion, by central differences in time.

    The follower starts at the origin heading along x (so F_i = W at t = 0) and moves along a
    curve with velocity v along its heading and turn rate omega; the leader moves with world
    velocity w. ``rel(t) = R(theta(t))^T (p_leader(t) - p_follower(t))`` (eq. 3).
    """
    v, om = u

    def rel(t):
        th = om * t
        pf = np.array([v * t, 0.0])  # first order is all a central difference needs
        d = r + w * t - pf
        c, s = math.cos(th), math.sin(th)
        return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])

    return (h_ref(rel(eps), intr, k) - h_ref(rel(-eps), intr, k)) / (2 * eps)


@SETTINGS
@given(
    rm=st.floats(-0.99, 0.99),
    rn=st.floats(-0.99, -0.1),
    w=st.tuples(st.floats(-2, 2), st.floats(-2, 2)),
    u=st.tuples(st.floats(-1.5, 1.5), st.floats(-2, 2)),
    gamma=st.floats(0.1, 10.0),
    margin=st.floats(0.0, 0.5),
    k=ks,
    cam=st.sampled_from(sorted(INTRS)),
)
def test_continuous_row_is_hdot_plus_alpha(rm, rn, w, u, gamma, margin, k, cam):
    """A u - b = dh/dt + gamma (h - margin), dh/dt along r' = M(r) u + w."""
    intr = INTRS[cam]
    r = point_from_ratios(rm, rn, intr)
    w, u = np.array(w), np.array(u)
    A, b, h = continuous_row(r, w, intr, k, gamma, margin)
    assert A.shape == (2,) and np.shape(b) == () and np.shape(h) == ()
    assert h == pytest.approx(h_ref(r, intr, k), rel=1e-12, abs=1e-12)
    lhs = float(A @ u - b)
    hdot = relative_rate_fd(r, w, u, intr, k)
    rhs = hdot + gamma * (h_ref(r, intr, k) - margin)
    scale = 1.0 + abs(hdot) + gamma + np.abs(A).sum() * 3
    assert lhs == pytest.approx(rhs, abs=1e-6 * scale)


def test_continuous_row_broadcasts():
    rng = np.random.default_rng(1)
    r = np.stack(
        [
            point_from_ratios(a, b, INTR_DEFAULT)
            for a, b in rng.uniform([-0.9, -0.9], [0.9, -0.2], size=(6, 2))
        ]
    ).reshape(3, 2, 2)
    w = rng.normal(size=(3, 2, 2))
    A, b, h = continuous_row(r, w, INTR_DEFAULT, 4, 2.0, 0.05)
    assert A.shape == (3, 2, 2) and b.shape == (3, 2) and h.shape == (3, 2)
    A1, b1, _ = continuous_row(r[2, 1], w[2, 1], INTR_DEFAULT, 4, 2.0, 0.05)
    np.testing.assert_allclose(A[2, 1], A1)
    assert b[2, 1] == pytest.approx(b1)


def test_discrete_target():
    assert discrete_target(np.array(0.8), 2.0, 0.05, 0.1) == pytest.approx(0.1 + 0.9 * 0.7)
    # gamma dt >= 1: the target is the margin itself
    assert discrete_target(np.array(0.8), 50.0, 0.05, 0.1) == pytest.approx(0.1)
    assert discrete_target(np.array(0.1), 2.0, 0.05, 0.1) == pytest.approx(0.1)
    # from h < 0 the promise h >= 0 after the step still binds: the target is 0 (issue 17),
    # and the recovery bound only where it is higher, just below h = 0
    assert discrete_target(np.array(-0.3), 2.0, 0.05, 0.1) == 0.0
    h0 = -0.1 * 0.1 / 0.9  # where eps + (1 - gamma dt)(h - eps) = 0
    assert discrete_target(np.array(h0 + 1e-3), 2.0, 0.05, 0.1) == pytest.approx(0.9e-3)


def h_next(r, w, u, dt, intr, k):
    return h_ref(predict_relative(r, w, np.asarray(u, float), dt), intr, k)


@pytest.mark.slow
@SETTINGS
@given(
    rm=st.floats(-0.95, 0.95),
    rn=st.floats(-0.95, -0.1),
    w=st.tuples(st.floats(-2, 2), st.floats(-2, 2)),
    u0=st.tuples(st.floats(-1.5, 1.5), st.floats(-2, 2)),
    dt=st.sampled_from([0.01, 0.05, 0.1]),
    target=st.floats(-0.2, 0.9),
    k=ks,
    cam=st.sampled_from(sorted(INTRS)),
)
def test_discrete_row_is_linearised_prediction(rm, rn, w, u0, dt, target, k, cam):
    intr = INTRS[cam]
    r = point_from_ratios(rm, rn, intr)
    w, u0 = np.array(w), np.array(u0)
    r_next = predict_relative(r, w, u0, dt)
    if r_next[0] <= 0.05:  # the prediction left the front of the camera: no barrier there
        return
    A, b, h_pred = discrete_row(r, w, u0, np.array(target), intr, k, dt)
    assert h_pred == pytest.approx(h_next(r, w, u0, dt, intr, k), rel=1e-10, abs=1e-10)
    fd = fd_grad(lambda q: h_next(r, w, q, dt, intr, k), u0, rel_step=1e-6)
    assert_close_vec(A, fd, rtol=2e-5)
    # A u >= b  <=>  g(u0) + A (u - u0) >= 0 with g = h(r+) - target
    assert float(b) == pytest.approx(float(A @ u0) - (h_pred - target), rel=1e-12, abs=1e-12)


@pytest.mark.slow
@SETTINGS
@given(
    rm=st.floats(-0.9, 0.9),
    rn=st.floats(-0.9, -0.15),
    w=st.tuples(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5)),
    u0=st.tuples(st.floats(-1.5, 1.5), st.floats(-2, 2)),
    kappa=st.floats(0.5, 5.0),
    seed=st.integers(0, 2**31),
    k=ks,
)
def test_discrete_row_robust_tightening(rm, rn, w, u0, kappa, seed, k):
    """With cov of (r, w), b rises by kappa * std of h(r+), sigma computed independently: the
    Jacobian of r+ in (r, w) and grad h at r+ by finite differences."""
    intr, dt = INTR_DEFAULT, 0.05
    r = point_from_ratios(rm, rn, intr)
    w, u0 = np.array(w), np.array(u0)
    if predict_relative(r, w, u0, dt)[0] <= 0.05:
        return
    rng = np.random.default_rng(seed)
    L = rng.normal(size=(4, 4)) * np.array([1e-2, 1e-2, 1e-1, 1e-1])[:, None]
    cov = L @ L.T
    target = np.array(0.2)
    A0, b0, h0 = discrete_row(r, w, u0, target, intr, k, dt)
    A1, b1, h1 = discrete_row(r, w, u0, target, intr, k, dt, cov=cov, robust=kappa)
    np.testing.assert_array_equal(A0, A1)
    assert h0 == h1

    z = np.concatenate([r, w])

    def r_next_of(zz):
        return predict_relative(zz[:2], zz[2:], u0, dt)

    J = np.stack([fd_grad(lambda zz, i=i: r_next_of(zz)[i], z, rel_step=1e-6) for i in range(2)])
    g = fd_grad(lambda q: h_ref(q, intr, k), r_next_of(z), rel_step=1e-7)
    sigma = math.sqrt(max(float(g @ J @ cov @ J.T @ g), 0.0))
    assert float(b1 - b0) == pytest.approx(kappa * sigma, rel=1e-4, abs=1e-9)
    # kappa = 0 or no covariance: no tightening
    _, b2, _ = discrete_row(r, w, u0, target, intr, k, dt, cov=cov, robust=0.0)
    assert float(b2) == float(b0)


def test_discrete_row_holds_exactly_at_the_linearisation_point():
    """If A u0 >= b the nonlinear condition h(r+(u0)) >= target holds (it is g(u0) >= 0)."""
    intr = INTR_DEFAULT
    rng = np.random.default_rng(3)
    for _ in range(50):
        r = point_from_ratios(rng.uniform(-0.95, 0.95), rng.uniform(-0.95, -0.2), intr)
        w, u0 = rng.normal(size=2), rng.uniform([-1.5, -2], [1.5, 2])
        target = np.array(rng.uniform(0, 0.8))
        A, b, h_pred = discrete_row(r, w, u0, target, intr, 4, 0.05)
        assert (float(A @ u0) >= float(b)) == (h_pred >= target) or abs(h_pred - target) < 1e-12


@pytest.mark.slow
def test_displacement_bound_tightening():
    """``displacement`` ``e`` in the row and condition terms (the contract's bound on a leader's
    unpredicted motion): the tightening is ``robust`` standard deviations of the predicted
    barrier plus the barrier's drop over the disc of radius ``e`` around the prediction
    (``displacement_drop``: issue 23, a bound over the disc, added to the noise's term), the
    same in the row and the exact condition."""
    from visform.safety.barrier import (
        barrier_grad_point,
        disc_gradient_bound,
        discrete_condition_terms,
        discrete_row_terms,
        displacement_drop,
    )
    from visform_env.dynamics import fill_transition, predict_terms, step_terms

    rng = np.random.default_rng(3)
    i = INTR_DEFAULT
    cam = (i.a_m, i.a_n, i.feature_height, i.a, i.b)
    dt = 0.05
    for _ in range(50):
        L = rng.normal(size=(4, 4)) * 0.05
        P = L @ L.T
        e, kappa = float(rng.uniform(0.0, 0.1)), float(rng.uniform(0.5, 3.0))
        x, y = rng.uniform(1.0, 5.0), rng.uniform(-1.0, 1.0)
        wx, wy = rng.normal(size=2)
        v, w = rng.uniform(-1.5, 1.5), rng.uniform(-2.0, 2.0)
        T = step_terms(v, w, dt)
        nx, ny = predict_terms(x, y, wx, wy, dt, T)
        hn, gx, gy = barrier_grad_point(nx, ny, *cam, 4)
        F = np.zeros((4, 4))
        fill_transition(math.atan2(T.sin_phi, T.cos_phi), dt, F)
        g4 = np.array([gx, gy]) @ F[:2]
        sigma = math.sqrt(g4 @ P @ g4)
        G = disc_gradient_bound(nx, ny, e, *cam, 4)
        assert G >= math.hypot(gx, gy) * (1 - 1e-12)  # it bounds the gradient at the centre
        drop = displacement_drop(hn, nx, ny, e, *cam, 4)
        assert drop <= e * G  # never looser than the gradient bound
        want = kappa * sigma + drop
        g0, _ = discrete_condition_terms(x, y, wx, wy, 0.3, *cam, 4, dt, P, 0.0, 0.0, T)
        g1, _ = discrete_condition_terms(x, y, wx, wy, 0.3, *cam, 4, dt, P, e, kappa, T)
        assert g0 - g1 == pytest.approx(want, rel=1e-9, abs=1e-15)
        r0 = discrete_row_terms(x, y, wx, wy, v, w, 0.3, *cam, 4, dt, P, 0.0, 0.0, T)
        r1 = discrete_row_terms(x, y, wx, wy, v, w, 0.3, *cam, 4, dt, P, e, kappa, T)
        assert r1[2] - r0[2] == pytest.approx(want, rel=1e-9, abs=1e-15)


def test_disc_gradient_bound_bounds_every_gradient_on_the_disc_and_is_tight_at_zero():
    """``disc_gradient_bound`` against the gradient sampled over its disc (border, close range,
    k = 2, 4, 8), and equal to ``|grad h|`` at the centre as the radius shrinks."""
    from visform.safety.barrier import barrier_grad_point, disc_gradient_bound

    rng = np.random.default_rng(23)
    i = INTR_DEFAULT
    cam = (i.a_m, i.a_n, i.feature_height, i.a, i.b)
    for k in (2, 4, 8):
        for _ in range(300):
            r = point_from_ratios(rng.uniform(-1.0, 1.0), rng.uniform(-1.0, -0.1), i)
            e = float(rng.uniform(0.0, 0.3)) * r[0]
            G = disc_gradient_bound(r[0], r[1], e, *cam, k)
            ang = rng.uniform(0, 2 * math.pi, 64)
            rad = e * np.sqrt(rng.uniform(0, 1, 64))
            for t, q in zip(ang, rad, strict=True):
                _, gx, gy = barrier_grad_point(r[0] + q * math.cos(t), r[1] + q * math.sin(t),
                                               *cam, k)  # fmt: skip
                assert math.hypot(gx, gy) <= G * (1 + 1e-12)
        _, gx, gy = barrier_grad_point(2.0, 0.3, *cam, k)
        assert disc_gradient_bound(2.0, 0.3, 1e-9, *cam, k) == pytest.approx(math.hypot(gx, gy),
                                                                             rel=1e-6)  # fmt: skip
    assert disc_gradient_bound(0.5, 0.0, 0.5, *cam, 4) == math.inf  # reaches the camera plane
    # a disc touching the least depth the camera projects from, exactly: no projection there
    # (visform_env.camera.project_point: x <= MIN_DEPTH is not in front)
    from visform_env.camera import MIN_DEPTH

    assert disc_gradient_bound(MIN_DEPTH, 0.0, 0.0, *cam, 4) == math.inf


def test_disc_barrier_floor_bounds_h_on_the_disc_and_is_close_to_its_minimum():
    """``disc_barrier_floor`` against ``h`` sampled over its disc (its edge, where the least
    ``h`` lies, and inside; border, close range, k = 2, 4, 8): never above any sample, and its
    drop from the centre within 2x the exact one (the densely sampled edge's least ``h``)."""
    from visform.safety.barrier import barrier_grad_point, disc_barrier_floor

    rng = np.random.default_rng(23)
    i = INTR_DEFAULT
    cam = (i.a_m, i.a_n, i.feature_height, i.a, i.b)
    edge = np.linspace(0, 2 * math.pi, 721)
    for k in (2, 4, 8):
        for _ in range(200):
            r = point_from_ratios(rng.uniform(-1.0, 1.0), rng.uniform(-1.0, -0.1), i)
            e = float(rng.uniform(0.0, 0.4)) * r[0]
            floor = disc_barrier_floor(r[0], r[1], e, *cam, k)
            h0 = barrier_grad_point(r[0], r[1], *cam, k)[0]
            rad = np.concatenate([np.full(edge.size, e), e * np.sqrt(rng.uniform(0, 1, 64))])
            ang = np.concatenate([edge, rng.uniform(0, 2 * math.pi, 64)])
            hs = [barrier_grad_point(r[0] + q * math.cos(t), r[1] + q * math.sin(t), *cam, k)[0]
                  for t, q in zip(ang, rad, strict=True)]  # fmt: skip
            assert floor <= min(hs) + 1e-12
            assert h0 - floor <= 2.0 * (h0 - min(hs)) + 1e-9
        h0 = barrier_grad_point(2.0, 0.3, *cam, k)[0]
        assert disc_barrier_floor(2.0, 0.3, 0.0, *cam, k) == pytest.approx(h0, rel=1e-12)
    assert disc_barrier_floor(0.5, 0.0, 0.5, *cam, 4) == -math.inf  # reaches the camera plane


def test_displacement_drop_is_the_smaller_bound_capped():
    """``displacement_drop``: ``min(e G, h - floor, TIGHTENING_CAP)``, 0 for ``e <= 0`` or NaN;
    the floor is the smaller for a large ``e`` (a following leader under delay: 0.38 m at
    1.4 m), the gradient bound for a small one."""
    from visform.safety.barrier import (
        TIGHTENING_CAP,
        barrier_grad_point,
        disc_barrier_floor,
        disc_gradient_bound,
        displacement_drop,
    )

    i = INTR_DEFAULT
    cam = (i.a_m, i.a_n, i.feature_height, i.a, i.b)
    for x, y, e in ((1.42, 0.21, 0.376), (2.0, 0.3, 1e-4), (3.0, -1.0, 0.1), (0.6, 0.5, 0.5)):
        h = barrier_grad_point(x, y, *cam, 4)[0]
        want = min(e * disc_gradient_bound(x, y, e, *cam, 4),
                   h - disc_barrier_floor(x, y, e, *cam, 4), TIGHTENING_CAP)  # fmt: skip
        assert displacement_drop(h, x, y, e, *cam, 4) == want
    h = barrier_grad_point(1.42, 0.21, *cam, 4)[0]
    assert displacement_drop(h, 1.42, 0.21, 0.376, *cam, 4) < 0.5 * 0.376 * disc_gradient_bound(
        1.42, 0.21, 0.376, *cam, 4)  # fmt: skip
    h = barrier_grad_point(2.0, 0.3, *cam, 4)[0]
    assert displacement_drop(h, 2.0, 0.3, 1e-4, *cam, 4) == pytest.approx(
        1e-4 * disc_gradient_bound(2.0, 0.3, 1e-4, *cam, 4), rel=1e-12)  # fmt: skip
    assert displacement_drop(h, 0.6, 0.0, 0.6, *cam, 4) == TIGHTENING_CAP  # behind the camera
    for e in (0.0, -1.0, math.nan):
        assert displacement_drop(h, 2.0, 0.3, e, *cam, 4) == 0.0


@pytest.mark.parametrize("k", [3, 0, 4.0, True])
def test_array_functions_reject_a_bad_k(k):
    """The numpy-facing functions validate k like the config does: an odd k would not bound
    negative pixels, and a silent int() of a float or bool would hide a caller's mistake."""
    pixel = np.array([[10.0, 5.0]])
    rel = np.array([[2.0, 0.3]])
    for call in (
        lambda: barrier(pixel, 320.0, 240.0, k),
        lambda: barrier_grad_pixel(pixel, 320.0, 240.0, k),
        lambda: barrier_and_grad(rel, INTR_DEFAULT, k),
        lambda: true_barrier(rel, INTR_DEFAULT, k),
    ):
        with pytest.raises(ValueError, match="barrier k must be an even integer"):
            call()


@pytest.mark.slow
def test_barrier_of_eq12_lives_in_the_env_layer():
    """The env reports the true barrier without importing the safety layer; visform.safety.barrier
    re-exports the same functions, not copies."""
    import visform.safety.barrier as sb
    import visform_env.image as im

    for name in ("barrier", "barrier_point", "true_barrier", "true_barrier_point",
                 "validate_k", "BARRIER_FLOOR"):  # fmt: skip
        assert getattr(sb, name) is getattr(im, name)
    code = (
        "import sys, visform_env, visform_env.core, visform_env.parallel, visform_env.batched, "
        "visform_env.scenario; "
        "print(sorted({'.'.join(m.split('.')[:2]) for m in sys.modules}"
        " & {'visform.safety', 'visform.baselines', 'visform.train'}))"
    )
    root = Path(__file__).resolve().parent.parent
    env = {**os.environ, "PYTHONPATH": str(root)}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=root,
                         env=env, check=True)  # fmt: skip
    assert out.stdout.strip() == "[]"
