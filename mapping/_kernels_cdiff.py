"""Compiled kernels of the certified map (numba), built lazily on first use.

Reached only through `mapping._kernels.cdiff()` (imported, and compiled or loaded from numba's
cache, on first use; `mapping._kernels.python(...)` gives the plain-Python versions).
`mapping.cdiff.reference` keeps an independent, vectorised numpy reference of every evaluation
and the tests check one against the other.

Layout of a map's steps (S steps, K centres each): `C (S, K, 3)` centres [m], `W (S, K, 3)`
weights [m], `c2 (S,)` = 1 / (2 sigma^2) [1/m^2]. Step s maps y -> y + sum_i W[s, i]
exp(-c2[s] |y - C[s, i]|^2).
"""

from __future__ import annotations

import math

import numpy as np

from mapping._kernels import njit


# -- evaluation -------------------------------------------------------------------------------
@njit
def _step_disp(
    y0: float,
    y1: float,
    y2: float,
    C: np.ndarray,
    W: np.ndarray,
    s: int,
    c2: float,
    want_jac: bool,
    D: np.ndarray,
) -> tuple[float, float, float]:
    """Displacement of step s at y and (into D (3, 3), when want_jac) its Jacobian."""
    d0 = 0.0
    d1 = 0.0
    d2 = 0.0
    if want_jac:
        for a in range(3):
            for b in range(3):
                D[a, b] = 0.0
    K = C.shape[1]
    for i in range(K):
        e0 = y0 - C[s, i, 0]
        e1 = y1 - C[s, i, 1]
        e2 = y2 - C[s, i, 2]
        k = math.exp(-c2 * (e0 * e0 + e1 * e1 + e2 * e2))
        w0 = W[s, i, 0]
        w1 = W[s, i, 1]
        w2 = W[s, i, 2]
        d0 += w0 * k
        d1 += w1 * k
        d2 += w2 * k
        if want_jac:
            g = -2.0 * c2 * k
            _add_outer(w0, w1, w2, g * e0, g * e1, g * e2, D)
    return d0, d1, d2


@njit
def _add_outer(
    u0: float, u1: float, u2: float, g0: float, g1: float, g2: float, D: np.ndarray
) -> None:
    """D += u (x) g."""
    D[0, 0] += u0 * g0
    D[0, 1] += u0 * g1
    D[0, 2] += u0 * g2
    D[1, 0] += u1 * g0
    D[1, 1] += u1 * g1
    D[1, 2] += u1 * g2
    D[2, 0] += u2 * g0
    D[2, 1] += u2 * g1
    D[2, 2] += u2 * g2


@njit
def _swirl(
    y0: float,
    y1: float,
    y2: float,
    Sw: np.ndarray,
    j: int,
    sign: float,
    want_jac: bool,
    D: np.ndarray,
) -> tuple[float, float, float]:
    """Swirl j: y -> o + R(sign theta, w) (y - o) with e = y - o, z = w . e, rho^2 = |e|^2 -
    z^2; into D its Jacobian R + (w x R e) (x) grad(theta) (det = 1: grad theta is normal to
    w x e). theta is `_gaussian_angle`'s, or `_hyperbolic_angle`'s when delta1 > 0.

    Sw[j] = (o (3), w (3, unit), theta0, c_rho, r0^2, c_z, c_q, delta0, delta1, edge).
    """
    e0 = y0 - Sw[j, 0]
    e1 = y1 - Sw[j, 1]
    e2 = y2 - Sw[j, 2]
    w0 = Sw[j, 3]
    w1 = Sw[j, 4]
    w2 = Sw[j, 5]
    z = w0 * e0 + w1 * e1 + w2 * e2
    r2 = e0 * e0 + e1 * e1 + e2 * e2
    if Sw[j, 12] > 0.0:
        th, ga, gz = _hyperbolic_angle(z, r2, Sw, j, want_jac)
    else:
        th, ga, gz = _gaussian_angle(z, r2, Sw, j)
    # grad theta = ga e + gz w
    th *= sign
    c = math.cos(th)
    sn = math.sin(th)
    x0 = w1 * e2 - w2 * e1
    x1 = w2 * e0 - w0 * e2
    x2 = w0 * e1 - w1 * e0
    r0 = c * e0 + sn * x0 + (1.0 - c) * z * w0
    r1 = c * e1 + sn * x1 + (1.0 - c) * z * w1
    r2_ = c * e2 + sn * x2 + (1.0 - c) * z * w2
    if want_jac:
        _rotation_matrix(c, sn, w0, w1, w2, D)
        if ga != 0.0 or gz != 0.0:
            ga *= sign
            gz *= sign
            g0 = ga * e0 + gz * w0
            g1 = ga * e1 + gz * w1
            g2 = ga * e2 + gz * w2
            _add_shear(r0, r1, r2_, w0, w1, w2, g0, g1, g2, D)
    return Sw[j, 0] + r0, Sw[j, 1] + r1, Sw[j, 2] + r2_


@njit
def _gaussian_angle(z: float, r2: float, Sw: np.ndarray, j: int) -> tuple[float, float, float]:
    """theta = theta0 exp(-c_rho D - c_q D^2 - c_z z^2), D = rho^2 - r0^2, and grad theta =
    ga e + gz w: -2 theta (a e + (c_z - a) z w) with a = c_rho + 2 c_q D (grad rho^2 = 2 (e -
    z w))."""
    c2s = Sw[j, 7]
    cz = Sw[j, 9]
    cq = Sw[j, 10]
    dl = r2 - z * z - Sw[j, 8]
    th = Sw[j, 6] * math.exp(-c2s * dl - cq * dl * dl - cz * z * z)
    ar = c2s + 2.0 * cq * dl
    return th, -2.0 * th * ar, -2.0 * th * (cz - ar) * z


@njit
def _ramp(t: float, edge: float) -> tuple[float, float]:
    """The hyperbolic swirl's profile h(t) and h'(t): 1 for t <= 0, 0 for t >= 1, between them
    a ramp of constant slope -1 / (1 - edge) with quadratic ends of width edge (C^1)."""
    s = 1.0 / (1.0 - edge)
    if t <= 0.0:
        return 1.0, 0.0
    if t < edge:
        return 1.0 - 0.5 * s * t * t / edge, -s * t / edge
    if t <= 1.0 - edge:
        return 1.0 - s * (t - 0.5 * edge), -s
    if t < 1.0:
        u = 1.0 - t
        return 0.5 * s * u * u / edge, -s * u / edge
    return 0.0, 0.0


@njit
def _hyperbolic_angle(
    z: float, r2: float, Sw: np.ndarray, j: int, want_grad: bool
) -> tuple[float, float, float]:
    """theta = theta0 h((delta - delta0) / (delta1 - delta0)) (`_ramp`) and grad theta = ga e +
    gz w, delta the hyperbolic distance of (rho, z) from (r_c, 0) in the half-plane rho > 0:
    cosh delta = (|e|^2 + r_c^2) / (2 r_c rho), r_c^2 = Sw[j, 8]. rho |grad delta| = 1, so the
    shear rho |grad theta| is at most theta0 / ((1 - edge) (delta1 - delta0)) everywhere."""
    rc2 = Sw[j, 8]
    rc = math.sqrt(rc2)
    d0 = Sw[j, 11]
    span = Sw[j, 12] - d0
    edge = Sw[j, 13]
    rho = math.sqrt(max(r2 - z * z, 0.0))
    if not rho > 1e-12 * rc:
        return 0.0, 0.0, 0.0  # on the axis: infinitely far (theta = 0 near it)
    u = ((rho - rc) * (rho - rc) + z * z) / (2.0 * rc * rho)
    delta = 2.0 * math.asinh(math.sqrt(0.5 * u))
    t = (delta - d0) / span
    h, dh = _ramp(t, edge)
    th = Sw[j, 6] * h
    if not want_grad or dh == 0.0:
        return th, 0.0, 0.0
    # grad theta = theta0 h' / span grad cosh(delta) / sinh(delta); near the centre (delta0 =
    # 0, t < edge) h' / sinh(delta) = -s (delta - delta0) / (edge span sinh(delta)), and
    # delta / sinh(delta) -> 1
    sh = math.sqrt(u * (u + 2.0))
    if t < edge:
        ratio = (delta - d0) / sh if sh > 1e-12 else 1.0
        f = -ratio / ((1.0 - edge) * edge * span * span)
    else:
        f = dh / (span * sh)
    f *= Sw[j, 6]
    # d cosh / d rho = (rho^2 - r_c^2 - z^2) / (2 r_c rho^2), d cosh / dz = z / (r_c rho),
    # grad rho = (e - z w) / rho
    ga = f * (rho * rho - rc2 - z * z) / (2.0 * rc * rho * rho * rho)
    return th, ga, f * z / (rc * rho) - ga * z


@njit
def _rotation_matrix(c: float, sn: float, w0: float, w1: float, w2: float, D: np.ndarray) -> None:
    """D = R(theta, w) = c I + s [w]x + (1 - c) w w^T."""
    D[0, 0] = c + (1.0 - c) * w0 * w0
    D[0, 1] = -sn * w2 + (1.0 - c) * w0 * w1
    D[0, 2] = sn * w1 + (1.0 - c) * w0 * w2
    D[1, 0] = sn * w2 + (1.0 - c) * w1 * w0
    D[1, 1] = c + (1.0 - c) * w1 * w1
    D[1, 2] = -sn * w0 + (1.0 - c) * w1 * w2
    D[2, 0] = -sn * w1 + (1.0 - c) * w2 * w0
    D[2, 1] = sn * w0 + (1.0 - c) * w2 * w1
    D[2, 2] = c + (1.0 - c) * w2 * w2


@njit
def _add_shear(
    r0: float,
    r1: float,
    r2: float,
    w0: float,
    w1: float,
    w2: float,
    g0: float,
    g1: float,
    g2: float,
    D: np.ndarray,
) -> None:
    """D += (w x R e) (x) grad theta."""
    _add_outer(w1 * r2 - w2 * r1, w2 * r0 - w0 * r2, w0 * r1 - w1 * r0, g0, g1, g2, D)


@njit
def eval_points(
    X: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    Sw: np.ndarray,
    C: np.ndarray,
    W: np.ndarray,
    c2: np.ndarray,
    want_jac: bool,
    Y: np.ndarray,
    J: np.ndarray,
) -> None:
    """Positions Y (N, 3) and, when want_jac, Jacobians J (N, 3, 3) of X (N, 3):
    affine, then the swirls Sw (n, 14), then the steps."""
    S = C.shape[0]
    D = np.zeros((3, 3))
    M = np.zeros((3, 3))
    T = np.zeros((3, 3))
    for n in range(X.shape[0]):
        x0 = X[n, 0]
        x1 = X[n, 1]
        x2 = X[n, 2]
        y0 = A[0, 0] * x0 + A[0, 1] * x1 + A[0, 2] * x2 + b[0]
        y1 = A[1, 0] * x0 + A[1, 1] * x1 + A[1, 2] * x2 + b[1]
        y2 = A[2, 0] * x0 + A[2, 1] * x1 + A[2, 2] * x2 + b[2]
        if want_jac:
            for a in range(3):
                for c in range(3):
                    M[a, c] = A[a, c]
        for j in range(Sw.shape[0]):
            y0, y1, y2 = _swirl(y0, y1, y2, Sw, j, 1.0, want_jac, D)
            if want_jac:
                for a in range(3):
                    for c in range(3):
                        T[a, c] = D[a, 0] * M[0, c] + D[a, 1] * M[1, c] + D[a, 2] * M[2, c]
                for a in range(3):
                    for c in range(3):
                        M[a, c] = T[a, c]
        for s in range(S):
            d0, d1, d2 = _step_disp(y0, y1, y2, C, W, s, c2[s], want_jac, D)
            if want_jac:
                # M <- (I + D) M
                for a in range(3):
                    for c in range(3):
                        T[a, c] = (
                            M[a, c] + D[a, 0] * M[0, c] + D[a, 1] * M[1, c] + D[a, 2] * M[2, c]
                        )
                for a in range(3):
                    for c in range(3):
                        M[a, c] = T[a, c]
            y0 += d0
            y1 += d1
            y2 += d2
        Y[n, 0] = y0
        Y[n, 1] = y1
        Y[n, 2] = y2
        if want_jac:
            for a in range(3):
                for c in range(3):
                    J[n, a, c] = M[a, c]


@njit
def max_gradient(
    X: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    Sw: np.ndarray,
    C: np.ndarray,
    W: np.ndarray,
    c2: np.ndarray,
) -> float:
    """The largest Jacobian spectral norm of the map over the points X (N, 3)."""
    return max_gradient_until(X, A, b, Sw, C, W, c2, math.inf)


@njit
def eval_rotvec(X: np.ndarray, P: np.ndarray, Om: np.ndarray, c2: float, out: np.ndarray) -> None:
    """Rotation-vector field out (N, 3) = sum_i Om[i] exp(-c2 |x - P[i]|^2) at X (N, 3)."""
    for n in range(X.shape[0]):
        r0 = 0.0
        r1 = 0.0
        r2 = 0.0
        for i in range(P.shape[0]):
            e0 = X[n, 0] - P[i, 0]
            e1 = X[n, 1] - P[i, 1]
            e2 = X[n, 2] - P[i, 2]
            k = math.exp(-c2 * (e0 * e0 + e1 * e1 + e2 * e2))
            r0 += Om[i, 0] * k
            r1 += Om[i, 1] * k
            r2 += Om[i, 2] * k
        out[n, 0] = r0
        out[n, 1] = r1
        out[n, 2] = r2


@njit
def eval_orientation(
    X: np.ndarray,
    Q: np.ndarray,
    P: np.ndarray,
    Om: np.ndarray,
    c2: float,
    q0: np.ndarray,
    out: np.ndarray,
) -> None:
    """Orientations out (N, 4) = exp(omega(x)) (x) q0 (x) Q[n] (wxyz, Hamilton)."""
    R = np.zeros((X.shape[0], 3))
    eval_rotvec(X, P, Om, c2, R)
    for n in range(X.shape[0]):
        # b = q0 (x) q
        aw, ax, ay, az = q0[0], q0[1], q0[2], q0[3]
        cw, cx, cy, cz = Q[n, 0], Q[n, 1], Q[n, 2], Q[n, 3]
        bw = aw * cw - ax * cx - ay * cy - az * cz
        bx = aw * cx + ax * cw + ay * cz - az * cy
        by = aw * cy - ax * cz + ay * cw + az * cx
        bz = aw * cz + ax * cy - ay * cx + az * cw
        ang = math.sqrt(R[n, 0] ** 2 + R[n, 1] ** 2 + R[n, 2] ** 2)
        ew = math.cos(0.5 * ang)
        sc = math.sin(0.5 * ang) / ang if ang > 1e-12 else 0.5
        ex = R[n, 0] * sc
        ey = R[n, 1] * sc
        ez = R[n, 2] * sc
        ow = ew * bw - ex * bx - ey * by - ez * bz
        ox = ew * bx + ex * bw + ey * bz - ez * by
        oy = ew * by - ex * bz + ey * bw + ez * bx
        oz = ew * bz + ex * by - ey * bx + ez * bw
        nrm = math.sqrt(ow * ow + ox * ox + oy * oy + oz * oz)
        out[n, 0] = ow / nrm
        out[n, 1] = ox / nrm
        out[n, 2] = oy / nrm
        out[n, 3] = oz / nrm


@njit
def pose_one(
    p: np.ndarray,
    q: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    Sw: np.ndarray,
    C: np.ndarray,
    W: np.ndarray,
    c2: np.ndarray,
    P: np.ndarray,
    Om: np.ndarray,
    c2o: float,
    q0: np.ndarray,
    has_ori: bool,
    out: np.ndarray,
) -> bool:
    """One pose: out[:3] = position, out[3:] = orientation (w >= 0) of p (3,), q (4,).

    Returns False (out untouched) when p or q is not finite or q is (nearly) zero, so that
    the caller can raise its usual error; q need not be normalised.
    """
    qn = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if not (math.isfinite(p[0] + p[1] + p[2]) and math.isfinite(qn)) or qn < 1e-9:
        return False
    X = np.empty((1, 3))
    X[0, 0] = p[0]
    X[0, 1] = p[1]
    X[0, 2] = p[2]
    Y = np.empty((1, 3))
    J = np.empty((0, 3, 3))
    eval_points(X, A, b, Sw, C, W, c2, False, Y, J)
    out[0] = Y[0, 0]
    out[1] = Y[0, 1]
    out[2] = Y[0, 2]
    Qn = np.empty((1, 4))
    for i in range(4):
        Qn[0, i] = q[i] / qn
    if has_ori:
        O = np.empty((1, 4))
        eval_orientation(X, Qn, P, Om, c2o, q0, O)
        for i in range(4):
            Qn[0, i] = O[0, i]
    sgn = -1.0 if Qn[0, 0] < 0 else 1.0
    for i in range(4):
        out[3 + i] = sgn * Qn[0, i]
    return True


@njit
def invert_points(
    Y: np.ndarray,
    Ainv: np.ndarray,
    b: np.ndarray,
    Sw: np.ndarray,
    C: np.ndarray,
    W: np.ndarray,
    c2: np.ndarray,
    tol: float,
    max_iter: int,
    X: np.ndarray,
) -> int:
    """Preimages X (N, 3) of Y (N, 3), undoing the steps in reverse order.

    Each step y = x + d(x) has Lip(d) < 1 (the certificate), so x = y - d(x) is a contraction
    with a unique fixed point; Newton on x + d(x) - y converges quadratically and the
    fixed-point update is the fallback whenever a Newton step does not reduce the residual.
    Returns the number of points that did not reach `tol` in some step (0 on success).
    """
    S = C.shape[0]
    D = np.zeros((3, 3))
    failed = 0
    for n in range(Y.shape[0]):
        y0 = Y[n, 0]
        y1 = Y[n, 1]
        y2 = Y[n, 2]
        ok = True
        for s in range(S - 1, -1, -1):
            d0, d1, d2 = _step_disp(y0, y1, y2, C, W, s, c2[s], False, D)
            x0 = y0 - d0
            x1 = y1 - d1
            x2 = y2 - d2
            conv = False
            for _ in range(max_iter):
                d0, d1, d2 = _step_disp(x0, x1, x2, C, W, s, c2[s], True, D)
                f0 = x0 + d0 - y0
                f1 = x1 + d1 - y1
                f2 = x2 + d2 - y2
                err = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
                if err <= tol:
                    conv = True
                    break
                # Newton: solve (I + D) dx = -f by Cramer's rule (det > 0 by the certificate)
                m00 = 1.0 + D[0, 0]
                m01 = D[0, 1]
                m02 = D[0, 2]
                m10 = D[1, 0]
                m11 = 1.0 + D[1, 1]
                m12 = D[1, 2]
                m20 = D[2, 0]
                m21 = D[2, 1]
                m22 = 1.0 + D[2, 2]
                c00 = m11 * m22 - m12 * m21
                c01 = m02 * m21 - m01 * m22
                c02 = m01 * m12 - m02 * m11
                c10 = m12 * m20 - m10 * m22
                c11 = m00 * m22 - m02 * m20
                c12 = m02 * m10 - m00 * m12
                c20 = m10 * m21 - m11 * m20
                c21 = m01 * m20 - m00 * m21
                c22 = m00 * m11 - m01 * m10
                det = m00 * c00 + m01 * c10 + m02 * c20
                n0 = x0 - (c00 * f0 + c01 * f1 + c02 * f2) / det
                n1 = x1 - (c10 * f0 + c11 * f1 + c12 * f2) / det
                n2 = x2 - (c20 * f0 + c21 * f1 + c22 * f2) / det
                e0, e1, e2 = _step_disp(n0, n1, n2, C, W, s, c2[s], False, D)
                g0 = n0 + e0 - y0
                g1 = n1 + e1 - y1
                g2 = n2 + e2 - y2
                if math.sqrt(g0 * g0 + g1 * g1 + g2 * g2) < err:
                    x0, x1, x2 = n0, n1, n2
                else:
                    x0 = y0 - d0
                    x1 = y1 - d1
                    x2 = y2 - d2
            if not conv:
                ok = False
            y0, y1, y2 = x0, x1, x2
        if not ok:
            failed += 1
        # a swirl keeps rho and z, so its inverse is the rotation by -theta
        for j in range(Sw.shape[0] - 1, -1, -1):
            y0, y1, y2 = _swirl(y0, y1, y2, Sw, j, -1.0, False, D)
        z0 = y0 - b[0]
        z1 = y1 - b[1]
        z2 = y2 - b[2]
        X[n, 0] = Ainv[0, 0] * z0 + Ainv[0, 1] * z1 + Ainv[0, 2] * z2
        X[n, 1] = Ainv[1, 0] * z0 + Ainv[1, 1] * z1 + Ainv[1, 2] * z2
        X[n, 2] = Ainv[2, 0] * z0 + Ainv[2, 1] * z1 + Ainv[2, 2] * z2
    return failed


# -- the Lipschitz certificate ----------------------------------------------------------------
@njit
def sym_eigmax(a00: float, a11: float, a22: float, a01: float, a02: float, a12: float) -> float:
    """Largest eigenvalue of a symmetric positive semi-definite 3x3 matrix (closed form)."""
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    tr = a00 + a11 + a22
    # (nearly) diagonal, or so small that p^3 below would underflow: the largest diagonal
    # entry plus the off-diagonal mass bounds the eigenvalue (Gershgorin)
    if p1 <= 1e-30 * (tr * tr) or tr < 1e-60:
        off = math.sqrt(2.0 * p1)
        return max(a00, max(a11, a22)) + off
    else:
        q = tr / 3.0
        b00 = a00 - q
        b11 = a11 - q
        b22 = a22 - q
        p2 = b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * p1
        p = math.sqrt(p2 / 6.0)
        detb = (
            b00 * (b11 * b22 - a12 * a12)
            - a01 * (a01 * b22 - a12 * a02)
            + a02 * (a01 * a12 - b11 * a02)
        )
        r = detb / (2.0 * p * p * p)
        r = min(1.0, max(-1.0, r))
        lam = q + 2.0 * p * math.cos(math.acos(r) / 3.0)
    # accurate to rounding (covered by the caller's margin); never below the largest diagonal
    return max(lam, max(a00, max(a11, a22)), 0.0)


@njit
def spectral_norm3(D: np.ndarray) -> float:
    """Largest singular value of a 3x3 matrix, rounded up by a relative 1e-12."""
    a00 = D[0, 0] * D[0, 0] + D[1, 0] * D[1, 0] + D[2, 0] * D[2, 0]
    a11 = D[0, 1] * D[0, 1] + D[1, 1] * D[1, 1] + D[2, 1] * D[2, 1]
    a22 = D[0, 2] * D[0, 2] + D[1, 2] * D[1, 2] + D[2, 2] * D[2, 2]
    a01 = D[0, 0] * D[0, 1] + D[1, 0] * D[1, 1] + D[2, 0] * D[2, 1]
    a02 = D[0, 0] * D[0, 2] + D[1, 0] * D[1, 2] + D[2, 0] * D[2, 2]
    a12 = D[0, 1] * D[0, 2] + D[1, 1] * D[1, 2] + D[2, 1] * D[2, 2]
    return math.sqrt(sym_eigmax(a00, a11, a22, a01, a02, a12)) * (1.0 + 1e-12)


@njit
def _third_envelope(r: float, sigma: float) -> float:
    """sup_{s >= r} of a bound of the third derivative of exp(-s^2 / (2 sigma^2)) at radius s.

    The third derivative is phi (-(e e e) / sigma^6 + sym(I e) / sigma^4), so for unit
    vectors |T(u, v, w)| <= phi (s^3 / sigma^6 + 3 s / sigma^4) = exp(-u^2/2) (u^3 + 3u) /
    sigma^3 with u = s / sigma, which rises to its peak at u = 3^(1/4) and then decreases.
    """
    u = max(r / sigma, 3.0**0.25)
    return math.exp(-0.5 * u * u) * (u * u * u + 3.0 * u) / (sigma * sigma * sigma)


@njit
def _fourth_envelope(r: float, sigma: float) -> float:
    """sup_{s >= r} of a bound of the fourth derivative of the kernel at radius s.

    Along a unit direction the fourth derivative is phi He4(a) / sigma^4 with He4(a) = a^4 -
    6 a^2 + 3 and |a| <= u = s / sigma, so it is at most exp(-u^2/2) (u^4 + 6 u^2 + 3) /
    sigma^4, which peaks at u^2 = sqrt(10) - 1 and then decreases. For a symmetric
    multilinear form the norm equals the sup over equal unit arguments (Banach), so this
    bounds the whole fourth-derivative tensor.
    """
    u = max(r / sigma, 1.4704)
    u2 = u * u
    return math.exp(-0.5 * u2) * (u2 * u2 + 6.0 * u2 + 3.0) / (sigma * sigma * sigma * sigma)


@njit
def _box_bound(
    bx: np.ndarray,
    bu: np.ndarray,
    nb: int,
    cx: float,
    cy: float,
    cz: float,
    hx: float,
    hy: float,
    hz: float,
    C: np.ndarray,
    W: np.ndarray,
    wn: np.ndarray,
    sigma: float,
    D: np.ndarray,
    T: np.ndarray,
    T3: np.ndarray,
) -> float:
    """||Dd(centre)||_2 of the box (centre c, half sides h); stores the box and an upper
    bound of ||Dd|| over it, by Taylor's theorem, at slot nb of bx (n, 6) and bu (n,).

    For x = centre + h in the box: Dd(x) = Dd(c) + D2d(c)[h] + D3d(c)[h, h] / 2 + R with
    ||D2d(c)[h]||_2 <= sqrt(lambda_max(G)) |h| (G the Gram matrix of the exact second
    derivative at the centre), ||D3d(c)[h, h]||_2 <= ||D3d(c)||_F |h|^2 (both exact at the
    centre, cancellations between the kernels included) and ||R|| <= |h|^3 / 6 sum_i |W_i|
    sup_box |D4 phi_i|; or, when smaller, the zero-order bound sum_i |W_i| sup_box
    |grad phi_i| (which settles boxes far from every centre at once).
    """
    c2 = 0.5 / (sigma * sigma)
    s2 = sigma * sigma
    for a in range(3):
        for b in range(3):
            D[a, b] = 0.0
            for c in range(3):
                T[a, b, c] = 0.0
    for a in range(3):
        for m in range(10):
            T3[a, m] = 0.0
    h3 = 0.0
    z0 = 0.0
    far = 0.0
    for i in range(C.shape[0]):
        e0 = cx - C[i, 0]
        e1 = cy - C[i, 1]
        e2 = cz - C[i, 2]
        q0 = max(0.0, abs(e0) - hx)
        q1 = max(0.0, abs(e1) - hy)
        q2 = max(0.0, abs(e2) - hz)
        rmin = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2)
        # zero order: one kernel's gradient norm (r / sigma^2) phi(r) peaks at r = sigma
        ur = max(rmin / sigma, 1.0)
        gmax = wn[i] * ur * math.exp(-0.5 * ur * ur) / sigma
        if rmin > 4.0 * sigma:
            # a far centre adds at most gmax anywhere in the box: bound it, skip its terms
            far += gmax
            continue
        z0 += gmax
        h3 += wn[i] * _fourth_envelope(rmin, sigma)
        k = math.exp(-c2 * (e0 * e0 + e1 * e1 + e2 * e2))
        g = -k / s2
        w0 = W[i, 0]
        w1 = W[i, 1]
        w2 = W[i, 2]
        D[0, 0] += w0 * g * e0
        D[0, 1] += w0 * g * e1
        D[0, 2] += w0 * g * e2
        D[1, 0] += w1 * g * e0
        D[1, 1] += w1 * g * e1
        D[1, 2] += w1 * g * e2
        D[2, 0] += w2 * g * e0
        D[2, 1] += w2 * g * e1
        D[2, 2] += w2 * g * e2
        # Hessian of phi_i: k (e e^T / sigma^4 - I / sigma^2)
        kk = k / (s2 * s2)
        h00 = kk * e0 * e0 + g
        h11 = kk * e1 * e1 + g
        h22 = kk * e2 * e2 + g
        h01 = kk * e0 * e1
        h02 = kk * e0 * e2
        h12 = kk * e1 * e2
        # third derivative of phi_i: k (-e_b e_c e_d / sigma^6 + sym(delta e) / sigma^4),
        # its 10 distinct entries (b <= c <= d)
        k6 = -kk / s2
        t000 = k6 * e0 * e0 * e0 + 3.0 * kk * e0
        t001 = k6 * e0 * e0 * e1 + kk * e1
        t002 = k6 * e0 * e0 * e2 + kk * e2
        t011 = k6 * e0 * e1 * e1 + kk * e0
        t012 = k6 * e0 * e1 * e2
        t022 = k6 * e0 * e2 * e2 + kk * e0
        t111 = k6 * e1 * e1 * e1 + 3.0 * kk * e1
        t112 = k6 * e1 * e1 * e2 + kk * e2
        t122 = k6 * e1 * e2 * e2 + kk * e1
        t222 = k6 * e2 * e2 * e2 + 3.0 * kk * e2
        for a in range(3):
            w = W[i, a]
            T3[a, 0] += w * t000
            T3[a, 1] += w * t001
            T3[a, 2] += w * t002
            T3[a, 3] += w * t011
            T3[a, 4] += w * t012
            T3[a, 5] += w * t022
            T3[a, 6] += w * t111
            T3[a, 7] += w * t112
            T3[a, 8] += w * t122
            T3[a, 9] += w * t222
            T[a, 0, 0] += w * h00
            T[a, 1, 1] += w * h11
            T[a, 2, 2] += w * h22
            T[a, 0, 1] += w * h01
            T[a, 0, 2] += w * h02
            T[a, 1, 2] += w * h12
    # sup_{|h| = 1} ||sum_a h_a T_a||_2 <= sqrt(lambda_max(G)), G_ab = <T_a, T_b>_F, where
    # T_a = dDd/dx_a[., .] is the matrix T[:, :, a] (T is symmetric in its last two indices)
    T[0, 1, 0] = T[0, 0, 1]
    T[0, 2, 0] = T[0, 0, 2]
    T[0, 2, 1] = T[0, 1, 2]
    T[1, 1, 0] = T[1, 0, 1]
    T[1, 2, 0] = T[1, 0, 2]
    T[1, 2, 1] = T[1, 1, 2]
    T[2, 1, 0] = T[2, 0, 1]
    T[2, 2, 0] = T[2, 0, 2]
    T[2, 2, 1] = T[2, 1, 2]
    g00 = 0.0
    g11 = 0.0
    g22 = 0.0
    g01 = 0.0
    g02 = 0.0
    g12 = 0.0
    for a in range(3):
        for b in range(3):
            t0 = T[a, b, 0]
            t1 = T[a, b, 1]
            t2 = T[a, b, 2]
            g00 += t0 * t0
            g11 += t1 * t1
            g22 += t2 * t2
            g01 += t0 * t1
            g02 += t0 * t2
            g12 += t1 * t2
    tf = sym_eigmax(g00, g11, g22, g01, g02, g12)
    val = spectral_norm3(D)
    rad = math.sqrt(hx * hx + hy * hy + hz * hz)
    # ||D3d(c)||_F^2 with the multiplicities of the distinct entries (1, 3 or 6)
    f3 = 0.0
    for a in range(3):
        f3 += T3[a, 0] ** 2 + T3[a, 6] ** 2 + T3[a, 9] ** 2
        f3 += 3.0 * (
            T3[a, 1] ** 2
            + T3[a, 2] ** 2
            + T3[a, 3] ** 2
            + T3[a, 5] ** 2
            + T3[a, 7] ** 2
            + T3[a, 8] ** 2
        )
        f3 += 6.0 * T3[a, 4] ** 2
    taylor = (
        val
        + rad * math.sqrt(tf) * (1.0 + 1e-12)
        + 0.5 * rad * rad * math.sqrt(f3) * (1.0 + 1e-12)
        + rad * rad * rad * h3 / 6.0
    )
    # `val` leaves out the far centres (at most `far`): a lower bound only up to `far`, which
    # is harmless (lower bounds only decide which boxes to split, never the result)
    bx[nb, 0] = cx
    bx[nb, 1] = cy
    bx[nb, 2] = cz
    bx[nb, 3] = hx
    bx[nb, 4] = hy
    bx[nb, 5] = hz
    bu[nb] = (min(taylor, z0) + far) * (1.0 + 1e-12)
    return val


@njit
def lipschitz_sample(C: np.ndarray, W: np.ndarray, sigma: float) -> float:
    """A fast estimate (a sampled value, no bound) of Lip(d), for ranking candidate fits:
    max ||Dd|| over each centre and 26 points at distance sigma around it."""
    K = C.shape[0]
    c2 = 0.5 / (sigma * sigma)
    D = np.zeros((3, 3))
    best = 0.0
    for i in range(K):
        for a in range(-1, 2):
            for b in range(-1, 2):
                for c in range(-1, 2):
                    r = math.sqrt(a * a + b * b + c * c)
                    f = sigma / r if r > 0 else 0.0
                    _step_disp(
                        C[i, 0] + a * f,
                        C[i, 1] + b * f,
                        C[i, 2] + c * f,
                        C.reshape(1, K, 3),
                        W.reshape(1, K, 3),
                        0,
                        c2,
                        True,
                        D,
                    )
                    best = max(best, spectral_norm3(D))
    return best


@njit
def chol_solve(A: np.ndarray, R: np.ndarray, X: np.ndarray) -> float:
    """Solve A X = R (A (K, K) symmetric positive definite, R (K, 3)) by Cholesky, in place of
    LAPACK (whose threads stall on a loaded machine for these small systems). Returns the
    smallest pivot (<= 0: not positive definite, X undefined)."""
    K = A.shape[0]
    L = np.zeros((K, K))
    pmin = math.inf
    for j in range(K):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        pmin = min(pmin, s)
        if s <= 0.0:
            return s
        L[j, j] = math.sqrt(s)
        for i in range(j + 1, K):
            t = A[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / L[j, j]
    for c in range(R.shape[1]):
        for i in range(K):
            t = R[i, c]
            for k in range(i):
                t -= L[i, k] * X[k, c]
            X[i, c] = t / L[i, i]
        for i in range(K - 1, -1, -1):
            t = X[i, c]
            for k in range(i + 1, K):
                t -= L[k, i] * X[k, c]
            X[i, c] = t / L[i, i]
    return pmin


@njit
def lipschitz_bound(
    C: np.ndarray, W: np.ndarray, sigma: float, rel_tol: float, enough: float, max_boxes: int
) -> tuple[float, float, int]:
    """A certified upper bound of Lip(d) = sup_x ||Dd(x)||_2 over all of R^3.

    d(x) = sum_i W[i] exp(-|x - C[i]|^2 / (2 sigma^2)). Branch and bound over boxes covering
    the centres' bounding box grown by m sigma: a box's bound is a third-order Taylor bound
    around its centre (see `_box_bound`); boxes whose bound
    exceeds both (1 + rel_tol) times the best value seen and `enough` (a bound below `enough`
    is all the caller needs) are split in 2 across their longest side. Outside the grown box
    every centre is at least m sigma away, where ||Dd|| <= sum |W_i| gamma(m sigma) with
    gamma(r) = r / sigma^2 exp(-r^2 / (2 sigma^2)) the largest gradient of one kernel.
    Returns (upper bound, largest value seen (a lower bound), boxes evaluated).
    """
    K = C.shape[0]
    wn = np.zeros(K)
    wsum = 0.0
    for i in range(K):
        wn[i] = math.sqrt(W[i, 0] ** 2 + W[i, 1] ** 2 + W[i, 2] ** 2)
        wsum += wn[i]
    if wsum == 0.0:
        return 0.0, 0.0, 0
    lo0 = C[0, 0]
    hi0 = C[0, 0]
    lo1 = C[0, 1]
    hi1 = C[0, 1]
    lo2 = C[0, 2]
    hi2 = C[0, 2]
    for i in range(K):
        lo0 = min(lo0, C[i, 0])
        hi0 = max(hi0, C[i, 0])
        lo1 = min(lo1, C[i, 1])
        hi1 = max(hi1, C[i, 1])
        lo2 = min(lo2, C[i, 2])
        hi2 = max(hi2, C[i, 2])
    D = np.zeros((3, 3))
    T = np.zeros((3, 3, 3))
    T3 = np.zeros((3, 10))
    # values of ||Dd|| at each centre and 26 points at distance sigma around it (where one
    # kernel's gradient peaks; `lipschitz_sample`): a good lower bound early prunes most boxes
    lower = lipschitz_sample(C, W, sigma)
    # grow m until the outside is negligible against the scale of the field
    m = 4.0
    scale = wsum * math.exp(-0.5) / sigma
    while m < 40.0:
        out = wsum * (m / sigma) * math.exp(-0.5 * m * m)
        if out <= 1e-4 * max(lower, 1e-3 * scale):
            break
        m += 1.0
    outside = wsum * (m / sigma) * math.exp(-0.5 * m * m)
    # initial boxes: cubes of side ~ 3 sigma over the grown box (far ones settle at once)
    ext0 = hi0 - lo0 + 2.0 * m * sigma
    ext1 = hi1 - lo1 + 2.0 * m * sigma
    ext2 = hi2 - lo2 + 2.0 * m * sigma
    side = 3.0 * sigma
    n0 = max(1, math.ceil(ext0 / side))
    n1 = max(1, math.ceil(ext1 / side))
    n2 = max(1, math.ceil(ext2 / side))
    cap = max(max_boxes, 8 * n0 * n1 * n2 + 8)
    bx = np.empty((cap, 6))
    bu = np.empty(cap)
    nb = 0
    for a in range(n0):
        for b in range(n1):
            for c in range(n2):
                hx = 0.5 * ext0 / n0
                hy = 0.5 * ext1 / n1
                hz = 0.5 * ext2 / n2
                cx = lo0 - m * sigma + (2 * a + 1) * hx
                cy = lo1 - m * sigma + (2 * b + 1) * hy
                cz = lo2 - m * sigma + (2 * c + 1) * hz
                v = _box_bound(bx, bu, nb, cx, cy, cz, hx, hy, hz, C, W, wn, sigma, D, T, T3)
                lower = max(lower, v)
                nb += 1
    evaluated = nb
    settled = outside
    while nb > 0:
        # pop the last box; settle it or split it
        nb -= 1
        u = bu[nb]
        if u <= lower * (1.0 + rel_tol) or u <= enough:
            settled = max(settled, u)
            continue
        if nb + 8 > cap or evaluated >= max_boxes:
            # out of budget: the remaining bounds are still valid, only looser
            settled = max(settled, u)
            for j in range(nb):
                settled = max(settled, bu[j])
            nb = 0
            break
        cx = bx[nb, 0]
        cy = bx[nb, 1]
        cz = bx[nb, 2]
        hx = bx[nb, 3]
        hy = bx[nb, 4]
        hz = bx[nb, 5]
        # split in two across the longest side (finer than in 8: fewer boxes in all)
        ax = 0
        if hy > hx and hy >= hz:
            ax = 1
        elif hz > hx and hz > hy:
            ax = 2
        for a in range(2):
            sg = 2 * a - 1
            ccx = cx
            ccy = cy
            ccz = cz
            nhx = hx
            nhy = hy
            nhz = hz
            if ax == 0:
                nhx = 0.5 * hx
                ccx = cx + sg * nhx
            elif ax == 1:
                nhy = 0.5 * hy
                ccy = cy + sg * nhy
            else:
                nhz = 0.5 * hz
                ccz = cz + sg * nhz
            v = _box_bound(bx, bu, nb, ccx, ccy, ccz, nhx, nhy, nhz, C, W, wn, sigma, D, T, T3)
            lower = max(lower, v)
            nb += 1
            evaluated += 1
    return max(settled, lower), lower, evaluated


# -- candidate ranking ------------------------------------------------------------------------
@njit
def nn_scale(Q: np.ndarray) -> float:
    """Median nearest-neighbour distance of the points Q (K >= 2, 3)."""
    K = Q.shape[0]
    dmin = np.empty(K)
    for i in range(K):
        best = math.inf
        for j in range(K):
            if j != i:
                e0 = Q[i, 0] - Q[j, 0]
                e1 = Q[i, 1] - Q[j, 1]
                e2 = Q[i, 2] - Q[j, 2]
                best = min(best, math.sqrt(e0 * e0 + e1 * e1 + e2 * e2))
        dmin[i] = best
    dmin.sort()
    h = K // 2
    if K % 2 == 1:
        return dmin[h]
    return 0.5 * (dmin[h - 1] + dmin[h])


@njit
def _residuals(G: np.ndarray, Q: np.ndarray, R: np.ndarray) -> float:
    """R <- G - Q (K, 3); the largest residual norm [m]."""
    err = 0.0
    for i in range(Q.shape[0]):
        r0 = G[i, 0] - Q[i, 0]
        r1 = G[i, 1] - Q[i, 1]
        r2 = G[i, 2] - Q[i, 2]
        R[i, 0] = r0
        R[i, 1] = r1
        R[i, 2] = r2
        err = max(err, math.sqrt(r0 * r0 + r1 * r1 + r2 * r2))
    return err


@njit
def _kernel_matrix(Q: np.ndarray, sigma: float, Kmat: np.ndarray) -> None:
    """Kmat <- the Gaussian kernel matrix (K, K) of width sigma [m] at the centres Q."""
    K = Q.shape[0]
    den = 2.0 * sigma * sigma
    for i in range(K):
        for j in range(K):
            e0 = Q[i, 0] - Q[j, 0]
            e1 = Q[i, 1] - Q[j, 1]
            e2 = Q[i, 2] - Q[j, 2]
            Kmat[i, j] = math.exp(-(e0 * e0 + e1 * e1 + e2 * e2) / den)


@njit
def _store_step(Q: np.ndarray, Wt: np.ndarray, t: float, C: np.ndarray, W: np.ndarray) -> None:
    """A step's centres C <- Q and weights W <- t Wt (K, 3)."""
    for i in range(Q.shape[0]):
        for a in range(3):
            C[i, a] = Q[i, a]
            W[i, a] = t * Wt[i, a]


@njit
def _advance(Kmat: np.ndarray, W: np.ndarray, Q: np.ndarray) -> None:
    """Q <- Q + Kmat W: the keypoints moved by the step with weights W (K, 3)."""
    K = Q.shape[0]
    for i in range(K):
        d0 = 0.0
        d1 = 0.0
        d2 = 0.0
        for j in range(K):
            k = Kmat[i, j]
            d0 += k * W[j, 0]
            d1 += k * W[j, 1]
            d2 += k * W[j, 2]
        Q[i, 0] += d0
        Q[i, 1] += d1
        Q[i, 2] += d2


#: `_next_weights` outcomes (1 and 2 are the fits' own status codes)
_PROCEED = 0
_SINGULAR = 1
_FULL = 2
_CONVERGED = 3
_STOP = 4


@njit
def _next_weights(
    G: np.ndarray,
    Q: np.ndarray,
    R: np.ndarray,
    Kmat: np.ndarray,
    Wt: np.ndarray,
    width: float,
    tol_m: float,
    S: int,
    max_iterations: int,
    Cb: np.ndarray,
) -> tuple[int, float]:
    """The shared start of a fit iteration from the keypoints Q (K, 3): residuals R, and when
    another step is due, its width sigma, kernel matrix Kmat and interpolating weights Wt.
    Returns (outcome, sigma): _CONVERGED, _STOP (no further step can be made), _FULL (Cb has
    no room), _SINGULAR (a Cholesky pivot <= 1e-4) or _PROCEED."""
    K = Q.shape[0]
    if _residuals(G, Q, R) <= tol_m:
        return _CONVERGED, 0.0
    if max_iterations == S or K < 2:
        return _STOP, 0.0
    if Cb.shape[0] == S:
        return _FULL, 0.0
    sigma = width * nn_scale(Q)
    if not (sigma > 1e-7 and math.isfinite(sigma)):
        return _STOP, sigma
    _kernel_matrix(Q, sigma, Kmat)
    if chol_solve(Kmat, R, Wt) <= 1e-4:
        return _SINGULAR, sigma
    for i in range(K):
        for a in range(3):
            if not math.isfinite(Wt[i, a]):
                return _STOP, sigma
    return _PROCEED, sigma


@njit
def fit_sampled(
    Q0: np.ndarray,
    G: np.ndarray,
    width: float,
    mu: float,
    tol_m: float,
    max_iterations: int,
    min_step: float,
    X: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    Sw: np.ndarray,
    Cb: np.ndarray,
    Wb: np.ndarray,
    c2b: np.ndarray,
    g_stop: float,
) -> tuple[int, int, bool, float]:
    """The ranking fit of one candidate: `certified._fit_steps` with the sampled step bound
    (`lipschitz_sample`), from the keypoints Q0 (K, 3) where the affine part and the swirls
    put them, then the gradient estimate (`max_gradient` over X) of the map A, b, Sw and the
    steps. The steps go into Cb, Wb (max_iterations, K, 3) and c2b (max_iterations,).
    `g_stop` (inf: off) is the caller's "cannot win" threshold: the estimate is abandoned as
    soon as it exceeds it (a value > g_stop is returned), and a candidate that does not
    converge gets inf.

    Returns (status, steps, converged, gradient estimate); status 1: a kernel matrix was
    nearly singular (Cholesky pivot <= 1e-4), which needs the caller's eigen-decomposition
    fallback; status 2: more steps than Cb holds (the outputs are then undefined).
    """
    n = Cb.shape[0]
    sb, Lb, seenb = np.empty(n), np.empty(n), np.empty(n)
    status, S, converged = fit_steps(
        Q0, G, width, mu, tol_m, max_iterations, min_step, False, 0.0, 0.0, 0, Cb, Wb, sb, Lb, seenb
    )
    if status != 0:
        return status, S, False, 0.0
    for j in range(S):
        c2b[j] = 0.5 / (sb[j] * sb[j])
    if not converged and g_stop < math.inf:
        # at least three converged candidates rank before this one: its gradient is moot
        return 0, S, converged, math.inf
    return 0, S, converged, max_gradient_until(X, A, b, Sw, Cb[:S], Wb[:S], c2b[:S], g_stop)


@njit
def max_gradient_until(
    X: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    Sw: np.ndarray,
    C: np.ndarray,
    W: np.ndarray,
    c2: np.ndarray,
    stop: float,
) -> float:
    """`max_gradient` over X, evaluated in chunks of 16 points and returned as soon as it
    exceeds `stop` (then a value > stop, at most the full maximum)."""
    n = X.shape[0]
    Y = np.empty((16, 3))
    J = np.empty((16, 3, 3))
    g = 0.0
    for n0 in range(0, n, 16):
        n1 = min(n, n0 + 16)
        eval_points(X[n0:n1], A, b, Sw, C, W, c2, True, Y[: n1 - n0], J[: n1 - n0])
        for i in range(n1 - n0):
            g = max(g, spectral_norm3(J[i]))
        if g > stop:
            return g
    return g


@njit
def ring_scores(
    Q: np.ndarray,
    G: np.ndarray,
    o: np.ndarray,
    w: np.ndarray,
    th0: np.ndarray,
    c_rho: np.ndarray,
    r02: np.ndarray,
    c_z: np.ndarray,
    c_q: np.ndarray,
    r0: float,
    out: np.ndarray,
) -> None:
    """The predicted gradient of ring swirls (`certified._ring_scores_numpy`): for swirl n
    about o with axis w[n // m] (m = th0.size // w.shape[0]) and the flat parameter arrays
    th0, c_rho, r02, c_z, c_q (N,), out[n] = (the swirl's sampled sup ||J||) x (max_kl
    |G_k - G_l| / |Y_k - Y_l| of the keypoints Q (K, 3) after the swirl, Y)."""
    K = Q.shape[0]
    N = th0.shape[0]
    per = N // w.shape[0]
    dg2 = np.empty((K, K))
    for k in range(K):
        for l in range(K):
            e0 = G[k, 0] - G[l, 0]
            e1 = G[k, 1] - G[l, 1]
            e2 = G[k, 2] - G[l, 2]
            dg2[k, l] = e0 * e0 + e1 * e1 + e2 * e2
    ez = np.empty(7)
    E = np.empty((K, 3))
    for k in range(K):
        for a in range(3):
            E[k, a] = Q[k, a] - o[a]
    Y = np.empty((K, 3))
    for n in range(N):
        p = n // per
        w0 = w[p, 0]
        w1 = w[p, 1]
        w2 = w[p, 2]
        t0 = th0[n]
        cr = c_rho[n]
        rr = r02[n]
        cz = c_z[n]
        cq = c_q[n]
        for k in range(K):
            e0 = E[k, 0]
            e1 = E[k, 1]
            e2 = E[k, 2]
            z = e0 * w0 + e1 * w1 + e2 * w2
            dl = (e0 * e0 + e1 * e1 + e2 * e2) - z * z - rr
            th = t0 * math.exp(-cr * dl - cq * dl * dl - cz * z * z)
            c = math.cos(th)
            sn = math.sin(th)
            x0 = w1 * e2 - w2 * e1
            x1 = w2 * e0 - w0 * e2
            x2 = w0 * e1 - w1 * e0
            Y[k, 0] = c * e0 + sn * x0 + (1.0 - c) * z * w0
            Y[k, 1] = c * e1 + sn * x1 + (1.0 - c) * z * w1
            Y[k, 2] = c * e2 + sn * x2 + (1.0 - c) * z * w2
        # max |G_k - G_l|^2 / |Y_k - Y_l|^2 (one square root at the end)
        rest2 = 0.0
        for k in range(K):
            for l in range(k + 1, K):
                e0 = Y[k, 0] - Y[l, 0]
                e1 = Y[k, 1] - Y[l, 1]
                e2 = Y[k, 2] - Y[l, 2]
                rest2 = max(rest2, dg2[k, l] / max(e0 * e0 + e1 * e1 + e2 * e2, 1e-24))
        # the sampled shear over (rho, z): theta's profile is a product of a radial and an
        # axial factor
        for b in range(7):
            z = b * (2.5 / 6.0) * r0
            ez[b] = math.exp(-cz * z * z)
        sh = 0.0
        at0 = abs(t0)
        for a in range(9):
            rho = a * (3.0 / 8.0) * r0
            dl = rho * rho - rr
            ar = cr + 2.0 * cq * dl
            er = at0 * math.exp(-cr * dl - cq * dl * dl)
            for b in range(7):
                z = b * (2.5 / 6.0) * r0
                th = er * ez[b]
                sh = max(sh, 2.0 * th * rho * math.sqrt((ar * rho) ** 2 + (cz * z) ** 2))
        out[n] = (0.5 * sh + math.sqrt(1.0 + 0.25 * sh * sh)) * math.sqrt(rest2)


@njit
def ring_candidates(
    o: np.ndarray,
    uh: np.ndarray,
    r0: float,
    w: np.ndarray,
    ang: np.ndarray,
    widths: np.ndarray,
    lifts: np.ndarray,
    out: np.ndarray,
) -> None:
    """The ring swirls' parameters (`certified._ring_candidates`, flattened): out (P * A * A *
    L, 5) = (th0, c_rho, r0^2 of the ring, c_z, c_q) over the axes w (P, 3) with angles ang,
    the radial and axial widths (A,) and the lifts (L,), in C order."""
    A = widths.shape[0]
    L = lifts.shape[0]
    n = 0
    for p in range(w.shape[0]):
        zi = r0 * (w[p, 0] * uh[0] + w[p, 1] * uh[1] + w[p, 2] * uh[2])
        R2 = max(r0 * r0 - zi * zi, 1e-12 * r0 * r0)
        for a in range(A):
            cq = 0.5 / (2.0 * r0 * widths[a] * r0) ** 2
            for b in range(A):
                cz = 0.5 / (widths[b] * r0) ** 2
                th0 = ang[p] * math.exp(cz * (zi * zi))
                for m in range(L):
                    out[n, 0] = th0
                    out[n, 1] = lifts[m] * cq * R2
                    out[n, 2] = R2
                    out[n, 3] = cz
                    out[n, 4] = cq
                    n += 1


@njit
def fit_steps(
    Q0: np.ndarray,
    G: np.ndarray,
    width: float,
    mu: float,
    tol_m: float,
    max_iterations: int,
    min_step: float,
    certified: bool,
    looseness: float,
    rel_tol: float,
    max_boxes: int,
    Cb: np.ndarray,
    Wb: np.ndarray,
    sb: np.ndarray,
    Lb: np.ndarray,
    seenb: np.ndarray,
) -> tuple[int, int, bool]:
    """`certified._fit_steps` from the keypoints Q0 (K, 3): each step's Lipschitz bound is
    the proven one (`lipschitz_bound`, or the crude sum_i |W_i| max|grad phi| when smaller)
    when `certified`, else the sampled one (`lipschitz_sample`). Step j goes into Cb[j], Wb[j]
    (K, 3), sb[j] (sigma), Lb[j] (its bound, capped at mu) and seenb[j] (its sampled
    Lipschitz constant; certified only).

    Returns (status, steps, converged); status 1: a nearly singular kernel matrix (the
    caller's eigen-decomposition fallback is needed), 2: more steps than the buffers hold
    (then the outputs are undefined).
    """
    K = Q0.shape[0]
    Q = Q0.copy()
    Kmat = np.empty((K, K))
    R = np.empty((K, 3))
    Wt = np.empty((K, 3))
    S = 0
    converged = False
    for _ in range(max_iterations + 1):
        code, sigma = _next_weights(G, Q, R, Kmat, Wt, width, tol_m, S, max_iterations, Cb)
        if code == _CONVERGED:
            converged = True
            break
        if code == _STOP:
            break
        if code != _PROCEED:
            return code, S, False
        seen = 0.0
        if certified:
            wsum = 0.0
            for i in range(K):
                wsum += math.sqrt(Wt[i, 0] ** 2 + Wt[i, 1] ** 2 + Wt[i, 2] ** 2)
            upper, seen, _ = lipschitz_bound(Q, Wt, sigma, rel_tol, mu, max_boxes)
            crude = wsum * math.exp(-0.5) / sigma * (1 + 1e-12)
            ub = min(upper, crude)
        else:
            ub = lipschitz_sample(Q, Wt, sigma)
        t = 1.0 if ub <= mu else mu / ub
        if t < min_step or (certified and t < 0.5 and ub > looseness * seen):
            break
        _store_step(Q, Wt, t, Cb[S], Wb[S])
        sb[S] = sigma
        Lb[S] = min(ub, mu) if t == 1.0 else mu
        seenb[S] = t * seen
        _advance(Kmat, Wb[S], Q)
        S += 1
    return 0, S, converged


@njit
def crossing_pair(Q: np.ndarray, G: np.ndarray) -> tuple[int, int, float]:
    """The keypoint pair whose straight paths Q -> G come closest, relative to their
    distance (`certified._uncrossing_swirls`): (i, j, severity), the first minimum in row-major
    order (as numpy's argmin), severity = min_t |U + t V| / max(|U|, |U + V|) over t in
    [0, 1] (U = Q_i - Q_j, V the difference of their residuals)."""
    K = Q.shape[0]
    bi = 0
    bj = 0
    best = math.inf
    for i in range(K):
        for j in range(K):
            if i == j:
                continue
            u0 = Q[i, 0] - Q[j, 0]
            u1 = Q[i, 1] - Q[j, 1]
            u2 = Q[i, 2] - Q[j, 2]
            v0 = (G[i, 0] - Q[i, 0]) - (G[j, 0] - Q[j, 0])
            v1 = (G[i, 1] - Q[i, 1]) - (G[j, 1] - Q[j, 1])
            v2 = (G[i, 2] - Q[i, 2]) - (G[j, 2] - Q[j, 2])
            vv = v0 * v0 + v1 * v1 + v2 * v2
            t = -(u0 * v0 + u1 * v1 + u2 * v2) / (vv if vv > 0 else 1.0)
            t = min(max(t, 0.0), 1.0)
            d0 = u0 + t * v0
            d1 = u1 + t * v1
            d2 = u2 + t * v2
            dmin = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            e0 = u0 + v0
            e1 = u1 + v1
            e2 = u2 + v2
            scale = max(
                math.sqrt(u0 * u0 + u1 * u1 + u2 * u2), math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
            )
            sev = dmin / (scale if scale > 0 else 1.0)
            if sev < best:
                best = sev
                bi = i
                bj = j
    return bi, bj, best
