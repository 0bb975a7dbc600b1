"""numba kernels (imported, and compiled, only on first use through `mapping._kernels`).

Each kernel mirrors a numpy reference in `mapping.steps`, `mapping.twisted_affine` or
`mapping.tadiff`; `tests/mapping/test_kernels.py` compares them to 1e-12.
"""

from __future__ import annotations

import math

import numpy as np

from mapping._kernels import njit


@njit(inline="always")
def _sigmoid(z):
    return 0.5 * (1.0 + math.tanh(0.5 * z))


@njit
def _prefix_point(p, pre, out):
    """Twisted affine prefix of one point into out (3,)."""
    x = p[0] - pre[1]
    y = p[1] - pre[2]
    z = p[2] - pre[3]
    mode = int(pre[0])
    phi0 = pre[16]
    theta0 = pre[17]
    rho = pre[18]
    if mode == 1 and (phi0 != 0.0 or theta0 != 0.0):
        phi = phi0 * _sigmoid(rho * x)
        cp = math.cos(phi)
        sp = math.sin(phi)
        y1 = cp * y - sp * z
        z1 = sp * y + cp * z
        th = theta0 * _sigmoid(rho * y1)
        ct = math.cos(th)
        st = math.sin(th)
        wx = ct * x + st * z1
        wy = y1
        wz = -st * x + ct * z1
    elif mode == 2 and (phi0 != 0.0 or theta0 != 0.0):
        phi = phi0 * _sigmoid(rho * x)
        th = theta0 * _sigmoid(rho * y)
        wx = math.cos(th) * x
        wy = math.cos(phi) * y - math.sin(phi) * z
        wz = z
    else:
        wx = x
        wy = y
        wz = z
    for i in range(3):
        out[i] = pre[7 + 3 * i] * wx + pre[8 + 3 * i] * wy + pre[9 + 3 * i] * wz + pre[4 + i]


@njit
def _prefix_jac(p, pre, J):
    """Jacobian (3, 3) of the prefix at one point into J."""
    x = p[0] - pre[1]
    y = p[1] - pre[2]
    z = p[2] - pre[3]
    mode = int(pre[0])
    phi0 = pre[16]
    theta0 = pre[17]
    rho = pre[18]
    T = np.eye(3)
    if mode == 1 and (phi0 != 0.0 or theta0 != 0.0):
        sx = _sigmoid(rho * x)
        phi = phi0 * sx
        dphi = phi0 * rho * sx * (1.0 - sx)
        cp = math.cos(phi)
        sp = math.sin(phi)
        y1 = cp * y - sp * z
        z1 = sp * y + cp * z
        sy = _sigmoid(rho * y1)
        th = theta0 * sy
        dth = theta0 * rho * sy * (1.0 - sy)
        ct = math.cos(th)
        st = math.sin(th)
        x2 = ct * x + st * z1
        z2 = -st * x + ct * z1
        J1 = np.zeros((3, 3))
        J1[0, 0] = 1.0
        J1[1, 0] = -z1 * dphi
        J1[1, 1] = cp
        J1[1, 2] = -sp
        J1[2, 0] = y1 * dphi
        J1[2, 1] = sp
        J1[2, 2] = cp
        J2 = np.zeros((3, 3))
        J2[0, 0] = ct
        J2[0, 1] = dth * z2
        J2[0, 2] = st
        J2[1, 1] = 1.0
        J2[2, 0] = -st
        J2[2, 1] = -dth * x2
        J2[2, 2] = ct
        for i in range(3):
            for j in range(3):
                T[i, j] = J2[i, 0] * J1[0, j] + J2[i, 1] * J1[1, j] + J2[i, 2] * J1[2, j]
    elif mode == 2 and (phi0 != 0.0 or theta0 != 0.0):
        sx = _sigmoid(rho * x)
        phi = phi0 * sx
        dphi = phi0 * rho * sx * (1.0 - sx)
        sy = _sigmoid(rho * y)
        th = theta0 * sy
        dth = theta0 * rho * sy * (1.0 - sy)
        cp = math.cos(phi)
        sp = math.sin(phi)
        T[0, 0] = math.cos(th)
        T[0, 1] = -x * math.sin(th) * dth
        T[1, 0] = dphi * (-sp * y - cp * z)
        T[1, 1] = cp
        T[1, 2] = -sp
        T[2, 2] = 1.0
    for i in range(3):
        for j in range(3):
            J[i, j] = pre[7 + 3 * i] * T[0, j] + pre[8 + 3 * i] * T[1, j] + pre[9 + 3 * i] * T[2, j]


@njit
def _step_point(x, j, kind, centre, rho, vec, origin, axis, angle):
    """Position step j applied in place to x (3,)."""
    d0 = x[0] - centre[j, 0]
    d1 = x[1] - centre[j, 1]
    d2 = x[2] - centre[j, 2]
    r = rho[j]
    k = math.exp(-r * r * (d0 * d0 + d1 * d1 + d2 * d2))
    if kind[j] == 0:
        x[0] += k * vec[j, 0]
        x[1] += k * vec[j, 1]
        x[2] += k * vec[j, 2]
    else:
        w0 = axis[j, 0]
        w1 = axis[j, 1]
        w2 = axis[j, 2]
        u0 = x[0] - origin[j, 0]
        u1 = x[1] - origin[j, 1]
        u2 = x[2] - origin[j, 2]
        a = k * angle[j]
        c = math.cos(a)
        s = math.sin(a)
        wu = w0 * u0 + w1 * u1 + w2 * u2
        x[0] = origin[j, 0] + u0 * c + (w1 * u2 - w2 * u1) * s + w0 * wu * (1.0 - c)
        x[1] = origin[j, 1] + u1 * c + (w2 * u0 - w0 * u2) * s + w1 * wu * (1.0 - c)
        x[2] = origin[j, 2] + u2 * c + (w0 * u1 - w1 * u0) * s + w2 * wu * (1.0 - c)


@njit
def _ostep(x, q, j, o_centre, o_rho, o_axis, o_angle):
    """Orientation step j applied in place to q (4,) at position x."""
    d0 = x[0] - o_centre[j, 0]
    d1 = x[1] - o_centre[j, 1]
    d2 = x[2] - o_centre[j, 2]
    r = o_rho[j]
    k = math.exp(-r * r * (d0 * d0 + d1 * d1 + d2 * d2))
    h = 0.5 * k * o_angle[j]
    aw = math.cos(h)
    sh = math.sin(h)
    ax = sh * o_axis[j, 0]
    ay = sh * o_axis[j, 1]
    az = sh * o_axis[j, 2]
    bw = q[0]
    bx = q[1]
    by = q[2]
    bz = q[3]
    q[0] = aw * bw - ax * bx - ay * by - az * bz
    q[1] = aw * bx + ax * bw + ay * bz - az * by
    q[2] = aw * by - ax * bz + ay * bw + az * bx
    q[3] = aw * bz + ax * by - ay * bx + az * bw


@njit
def _position_into(p, x, kind, centre, rho, vec, origin, axis, angle, pre):
    if pre.shape[0] > 0:
        _prefix_point(p, pre, x)
    else:
        x[0] = p[0]
        x[1] = p[1]
        x[2] = p[2]
    for j in range(kind.shape[0]):
        _step_point(x, j, kind, centre, rho, vec, origin, axis, angle)


@njit
def _start_batch(P, pre):
    """Positions entering the first step: the prefix of every point (or a copy)."""
    n = P.shape[0]
    out = np.empty((n, 3))
    if pre.shape[0] > 0:
        x = np.empty(3)
        for i in range(n):
            _prefix_point(P[i], pre, x)
            out[i, 0] = x[0]
            out[i, 1] = x[1]
            out[i, 2] = x[2]
    else:
        for i in range(n):
            out[i, 0] = P[i, 0]
            out[i, 1] = P[i, 1]
            out[i, 2] = P[i, 2]
    return out


@njit
def _steps_batch(X, j0, j1, kind, centre, rho, vec, origin, axis, angle):
    """Position steps j0..j1-1 applied in place to all points X (N, 3), step by step (the
    loop over points innermost, with the step's parameters hoisted: ~10x faster than a loop
    over points calling a per-point kernel)."""
    n = X.shape[0]
    for j in range(j0, j1):
        c0 = centre[j, 0]
        c1 = centre[j, 1]
        c2 = centre[j, 2]
        r2 = rho[j] * rho[j]
        if kind[j] == 0:
            v0 = vec[j, 0]
            v1 = vec[j, 1]
            v2 = vec[j, 2]
            for i in range(n):
                d0 = X[i, 0] - c0
                d1 = X[i, 1] - c1
                d2 = X[i, 2] - c2
                k = math.exp(-r2 * (d0 * d0 + d1 * d1 + d2 * d2))
                X[i, 0] += k * v0
                X[i, 1] += k * v1
                X[i, 2] += k * v2
        else:
            w0 = axis[j, 0]
            w1 = axis[j, 1]
            w2 = axis[j, 2]
            o0 = origin[j, 0]
            o1 = origin[j, 1]
            o2 = origin[j, 2]
            th = angle[j]
            for i in range(n):
                d0 = X[i, 0] - c0
                d1 = X[i, 1] - c1
                d2 = X[i, 2] - c2
                a = math.exp(-r2 * (d0 * d0 + d1 * d1 + d2 * d2)) * th
                c = math.cos(a)
                sn = math.sin(a)
                u0 = X[i, 0] - o0
                u1 = X[i, 1] - o1
                u2 = X[i, 2] - o2
                wu = w0 * u0 + w1 * u1 + w2 * u2
                X[i, 0] = o0 + u0 * c + (w1 * u2 - w2 * u1) * sn + w0 * wu * (1.0 - c)
                X[i, 1] = o1 + u1 * c + (w2 * u0 - w0 * u2) * sn + w1 * wu * (1.0 - c)
                X[i, 2] = o2 + u2 * c + (w0 * u1 - w1 * u0) * sn + w2 * wu * (1.0 - c)


@njit
def position_batch(
    P, kind, centre, rho, vec, origin, axis, angle, o_centre, o_rho, o_axis, o_angle, pre
):
    X = _start_batch(P, pre)
    _steps_batch(X, 0, kind.shape[0], kind, centre, rho, vec, origin, axis, angle)
    return X


@njit
def position_one(
    p, kind, centre, rho, vec, origin, axis, angle, o_centre, o_rho, o_axis, o_angle, pre
):
    x = np.empty(3)
    _position_into(p, x, kind, centre, rho, vec, origin, axis, angle, pre)
    return x


@njit
def jacobian_batch(
    P, kind, centre, rho, vec, origin, axis, angle, o_centre, o_rho, o_axis, o_angle, pre
):
    """Jacobians (N, 3, 3) by the chain rule, step by step (points innermost)."""
    n = P.shape[0]
    X = _start_batch(P, pre)
    J = np.empty((n, 3, 3))
    if pre.shape[0] > 0:
        Jp = np.empty((3, 3))
        for i in range(n):
            _prefix_jac(P[i], pre, Jp)
            for a in range(3):
                for b in range(3):
                    J[i, a, b] = Jp[a, b]
    else:
        for i in range(n):
            for a in range(3):
                for b in range(3):
                    J[i, a, b] = 1.0 if a == b else 0.0
    for j in range(kind.shape[0]):
        c0 = centre[j, 0]
        c1 = centre[j, 1]
        c2 = centre[j, 2]
        r2 = rho[j] * rho[j]
        if kind[j] == 0:
            v0 = vec[j, 0]
            v1 = vec[j, 1]
            v2 = vec[j, 2]
            for i in range(n):
                d0 = X[i, 0] - c0
                d1 = X[i, 1] - c1
                d2 = X[i, 2] - c2
                k = math.exp(-r2 * (d0 * d0 + d1 * d1 + d2 * d2))
                g = -2.0 * r2 * k
                # (grad k)^T J, a row vector
                gJ0 = g * (d0 * J[i, 0, 0] + d1 * J[i, 1, 0] + d2 * J[i, 2, 0])
                gJ1 = g * (d0 * J[i, 0, 1] + d1 * J[i, 1, 1] + d2 * J[i, 2, 1])
                gJ2 = g * (d0 * J[i, 0, 2] + d1 * J[i, 1, 2] + d2 * J[i, 2, 2])
                J[i, 0, 0] += v0 * gJ0
                J[i, 0, 1] += v0 * gJ1
                J[i, 0, 2] += v0 * gJ2
                J[i, 1, 0] += v1 * gJ0
                J[i, 1, 1] += v1 * gJ1
                J[i, 1, 2] += v1 * gJ2
                J[i, 2, 0] += v2 * gJ0
                J[i, 2, 1] += v2 * gJ1
                J[i, 2, 2] += v2 * gJ2
                X[i, 0] += k * v0
                X[i, 1] += k * v1
                X[i, 2] += k * v2
        else:
            w0 = axis[j, 0]
            w1 = axis[j, 1]
            w2 = axis[j, 2]
            o0 = origin[j, 0]
            o1 = origin[j, 1]
            o2 = origin[j, 2]
            th = angle[j]
            R = np.empty((3, 3))
            T = np.empty((3, 3))
            for i in range(n):
                d0 = X[i, 0] - c0
                d1 = X[i, 1] - c1
                d2 = X[i, 2] - c2
                k = math.exp(-r2 * (d0 * d0 + d1 * d1 + d2 * d2))
                g = -2.0 * r2 * k
                gJ0 = g * (d0 * J[i, 0, 0] + d1 * J[i, 1, 0] + d2 * J[i, 2, 0])
                gJ1 = g * (d0 * J[i, 0, 1] + d1 * J[i, 1, 1] + d2 * J[i, 2, 1])
                gJ2 = g * (d0 * J[i, 0, 2] + d1 * J[i, 1, 2] + d2 * J[i, 2, 2])
                a = k * th
                c = math.cos(a)
                sn = math.sin(a)
                C = 1.0 - c
                R[0, 0] = c + w0 * w0 * C
                R[0, 1] = -w2 * sn + w0 * w1 * C
                R[0, 2] = w1 * sn + w0 * w2 * C
                R[1, 0] = w2 * sn + w1 * w0 * C
                R[1, 1] = c + w1 * w1 * C
                R[1, 2] = -w0 * sn + w1 * w2 * C
                R[2, 0] = -w1 * sn + w2 * w0 * C
                R[2, 1] = w0 * sn + w2 * w1 * C
                R[2, 2] = c + w2 * w2 * C
                u0 = X[i, 0] - o0
                u1 = X[i, 1] - o1
                u2 = X[i, 2] - o2
                ru0 = R[0, 0] * u0 + R[0, 1] * u1 + R[0, 2] * u2
                ru1 = R[1, 0] * u0 + R[1, 1] * u1 + R[1, 2] * u2
                ru2 = R[2, 0] * u0 + R[2, 1] * u1 + R[2, 2] * u2
                e0 = th * (w1 * ru2 - w2 * ru1)
                e1 = th * (w2 * ru0 - w0 * ru2)
                e2 = th * (w0 * ru1 - w1 * ru0)
                for a_ in range(3):
                    for m in range(3):
                        T[a_, m] = (
                            R[a_, 0] * J[i, 0, m] + R[a_, 1] * J[i, 1, m] + R[a_, 2] * J[i, 2, m]
                        )
                J[i, 0, 0] = T[0, 0] + e0 * gJ0
                J[i, 0, 1] = T[0, 1] + e0 * gJ1
                J[i, 0, 2] = T[0, 2] + e0 * gJ2
                J[i, 1, 0] = T[1, 0] + e1 * gJ0
                J[i, 1, 1] = T[1, 1] + e1 * gJ1
                J[i, 1, 2] = T[1, 2] + e1 * gJ2
                J[i, 2, 0] = T[2, 0] + e2 * gJ0
                J[i, 2, 1] = T[2, 1] + e2 * gJ1
                J[i, 2, 2] = T[2, 2] + e2 * gJ2
                X[i, 0] = o0 + ru0
                X[i, 1] = o1 + ru1
                X[i, 2] = o2 + ru2
    return J


@njit
def _pose_into(
    p, q, x, qo, kind, centre, rho, vec, origin, axis, angle, o_centre, o_rho, o_axis, o_angle, pre
):
    if pre.shape[0] > 0:
        _prefix_point(p, pre, x)
    else:
        x[0] = p[0]
        x[1] = p[1]
        x[2] = p[2]
    for a in range(4):
        qo[a] = q[a]
    nj = kind.shape[0]
    no = o_rho.shape[0]
    for j in range(max(nj, no)):
        if j < no:
            _ostep(x, qo, j, o_centre, o_rho, o_axis, o_angle)
        if j < nj:
            _step_point(x, j, kind, centre, rho, vec, origin, axis, angle)


@njit
def orientation_batch(
    P, Q, kind, centre, rho, vec, origin, axis, angle, o_centre, o_rho, o_axis, o_angle, pre
):
    X = _start_batch(P, pre)
    n = P.shape[0]
    out = Q.copy()
    nj = kind.shape[0]
    no = o_rho.shape[0]
    for j in range(no):
        c0 = o_centre[j, 0]
        c1 = o_centre[j, 1]
        c2 = o_centre[j, 2]
        r2 = o_rho[j] * o_rho[j]
        hth = 0.5 * o_angle[j]
        w0 = o_axis[j, 0]
        w1 = o_axis[j, 1]
        w2 = o_axis[j, 2]
        for i in range(n):
            d0 = X[i, 0] - c0
            d1 = X[i, 1] - c1
            d2 = X[i, 2] - c2
            h = math.exp(-r2 * (d0 * d0 + d1 * d1 + d2 * d2)) * hth
            aw = math.cos(h)
            sh = math.sin(h)
            ax = sh * w0
            ay = sh * w1
            az = sh * w2
            bw = out[i, 0]
            bx = out[i, 1]
            by = out[i, 2]
            bz = out[i, 3]
            out[i, 0] = aw * bw - ax * bx - ay * by - az * bz
            out[i, 1] = aw * bx + ax * bw + ay * bz - az * by
            out[i, 2] = aw * by - ax * bz + ay * bw + az * bx
            out[i, 3] = aw * bz + ax * by - ay * bx + az * bw
        if j < nj:
            _steps_batch(X, j, j + 1, kind, centre, rho, vec, origin, axis, angle)
    return out


@njit
def pose_one(
    p, q, kind, centre, rho, vec, origin, axis, angle, o_centre, o_rho, o_axis, o_angle, pre
):
    x = np.empty(3)
    qo = np.empty(4)
    _pose_into(
        p,
        q,
        x,
        qo,
        kind,
        centre,
        rho,
        vec,
        origin,
        axis,
        angle,
        o_centre,
        o_rho,
        o_axis,
        o_angle,
        pre,
    )
    if qo[0] < 0.0:
        for a in range(4):
            qo[a] = -qo[a]
    return x, qo


# -- TA-DIFF objective -------------------------------------------------------------------------


@njit
def _mat3(A, B, out):
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]


@njit
def ta_objective_into(A, W, G, eps2, g, work):
    """F_TA into the return value and its gradient into g (9,); work is (13, 3, 3) scratch.
    Mirrors mapping.tadiff._objective (the numpy reference)."""
    ax, ay, az = A[0], A[1], A[2]
    sxy, sxz, syz = A[3], A[4], A[5]
    cf, sf = math.cos(A[6]), math.sin(A[6])
    ct, st = math.cos(A[7]), math.sin(A[7])
    cs, ss = math.cos(A[8]), math.sin(A[8])
    Rx, Ry, Rz = work[0], work[1], work[2]
    dRx, dRy, dRz = work[3], work[4], work[5]
    Rx[:, :] = 0.0
    Rx[0, 0] = 1.0
    Rx[1, 1] = cf
    Rx[1, 2] = -sf
    Rx[2, 1] = sf
    Rx[2, 2] = cf
    Ry[:, :] = 0.0
    Ry[0, 0] = ct
    Ry[0, 2] = st
    Ry[1, 1] = 1.0
    Ry[2, 0] = -st
    Ry[2, 2] = ct
    Rz[:, :] = 0.0
    Rz[0, 0] = cs
    Rz[0, 1] = -ss
    Rz[1, 0] = ss
    Rz[1, 1] = cs
    Rz[2, 2] = 1.0
    dRx[:, :] = 0.0
    dRx[1, 1] = -sf
    dRx[1, 2] = -cf
    dRx[2, 1] = cf
    dRx[2, 2] = -sf
    dRy[:, :] = 0.0
    dRy[0, 0] = -st
    dRy[0, 2] = ct
    dRy[2, 0] = -ct
    dRy[2, 2] = -st
    dRz[:, :] = 0.0
    dRz[0, 0] = -ss
    dRz[0, 1] = -cs
    dRz[1, 0] = cs
    dRz[1, 1] = -ss
    RyRx, Rot, T1, T2 = work[6], work[7], work[8], work[9]
    ShRot, M = work[10], work[11]
    _mat3(Ry, Rx, RyRx)
    _mat3(Rz, RyRx, Rot)
    # ShRot = Sh @ Rot with Sh = [[1, sxy, sxz], [0, 1, syz], [0, 0, 1]]
    for j in range(3):
        ShRot[0, j] = Rot[0, j] + sxy * Rot[1, j] + sxz * Rot[2, j]
        ShRot[1, j] = Rot[1, j] + syz * Rot[2, j]
        ShRot[2, j] = Rot[2, j]
        M[0, j] = ax * ShRot[0, j]
        M[1, j] = ay * ShRot[1, j]
        M[2, j] = az * ShRot[2, j]
    K = W.shape[0]
    g00 = g01 = g02 = g10 = g11 = g12 = g20 = g21 = g22 = 0.0
    f = 0.0
    for k in range(K):
        w0 = W[k, 0]
        w1 = W[k, 1]
        w2 = W[k, 2]
        r0 = M[0, 0] * w0 + M[0, 1] * w1 + M[0, 2] * w2 - G[k, 0]
        r1 = M[1, 0] * w0 + M[1, 1] * w1 + M[1, 2] * w2 - G[k, 1]
        r2 = M[2, 0] * w0 + M[2, 1] * w1 + M[2, 2] * w2 - G[k, 2]
        nr = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2 + eps2)
        f += nr
        u0 = r0 / nr
        u1 = r1 / nr
        u2 = r2 / nr
        g00 += u0 * w0
        g01 += u0 * w1
        g02 += u0 * w2
        g10 += u1 * w0
        g11 += u1 * w1
        g12 += u1 * w2
        g20 += u2 * w0
        g21 += u2 * w1
        g22 += u2 * w2
    inv = 1.0 / K
    Gm = work[12]
    Gm[0, 0] = g00 * inv
    Gm[0, 1] = g01 * inv
    Gm[0, 2] = g02 * inv
    Gm[1, 0] = g10 * inv
    Gm[1, 1] = g11 * inv
    Gm[1, 2] = g12 * inv
    Gm[2, 0] = g20 * inv
    Gm[2, 1] = g21 * inv
    Gm[2, 2] = g22 * inv
    for i in range(9):
        g[i] = 0.0
    for j in range(3):
        g[0] += Gm[0, j] * ShRot[0, j]
        g[1] += Gm[1, j] * ShRot[1, j]
        g[2] += Gm[2, j] * ShRot[2, j]
        g[3] += Gm[0, j] * ax * Rot[1, j]
        g[4] += Gm[0, j] * ax * Rot[2, j]
        g[5] += Gm[1, j] * ay * Rot[2, j]
    # d M / d angle = S Sh dRot; with X = dRot, (S Sh X)_ij = s_i (Sh X)_ij
    for e in range(3):
        if e == 0:
            _mat3(Ry, dRx, T1)
            _mat3(Rz, T1, T2)
        elif e == 1:
            _mat3(dRy, Rx, T1)
            _mat3(Rz, T1, T2)
        else:
            _mat3(dRz, RyRx, T2)
        acc = 0.0
        for j in range(3):
            acc += Gm[0, j] * ax * (T2[0, j] + sxy * T2[1, j] + sxz * T2[2, j])
            acc += Gm[1, j] * ay * (T2[1, j] + syz * T2[2, j])
            acc += Gm[2, j] * az * T2[2, j]
        g[6 + e] = acc
    return f / K


@njit
def ta_objective(A, W, G, eps2):
    """F_TA and its gradient (allocating wrapper of ta_objective_into)."""
    g = np.empty(9)
    work = np.empty((13, 3, 3))
    f = ta_objective_into(A, W, G, eps2, g, work)
    return f, g


@njit
def ta_minimize(A0, lo, hi, W, G, eps2, maxiter, gtol, ftol):
    """Minimise F_TA over the box [lo, hi] (Table I's ranges) by BFGS on the bound-free
    parameters z with A = c + r sin(z) (c, r the box centre and half-width): a bounded
    quasi-Newton method whose iterates never leave the box. A0 is moved 2 % inside the box
    (at a bound, dA/dz = 0 would hold a parameter there). Returns (A, f, evaluations).
    Mirrors mapping.tadiff.minimize_box."""
    n = A0.shape[0]
    c = 0.5 * (lo + hi)
    r = 0.5 * (hi - lo)
    z = np.empty(n)
    zn = np.empty(n)
    x = np.empty(n)
    g = np.empty(n)
    gn = np.empty(n)
    gx = np.empty(n)
    d = np.empty(n)
    s = np.empty(n)
    y = np.empty(n)
    Hy = np.empty(n)
    work = np.empty((13, 3, 3))
    for i in range(n):
        a = min(max(A0[i], lo[i] + 0.02 * (hi[i] - lo[i])), hi[i] - 0.02 * (hi[i] - lo[i]))
        z[i] = math.asin(max(-1.0, min(1.0, (a - c[i]) / r[i])))
        x[i] = c[i] + r[i] * math.sin(z[i])
    f = ta_objective_into(x, W, G, eps2, gx, work)
    for i in range(n):
        g[i] = gx[i] * r[i] * math.cos(z[i])
    nfev = 1
    H = np.eye(n)
    first = True
    for _ in range(maxiter):
        dg = 0.0
        for i in range(n):
            acc = 0.0
            for j in range(n):
                acc -= H[i, j] * g[j]
            d[i] = acc
            dg += acc * g[i]
        if dg >= 0.0:
            H[:, :] = 0.0
            first = True
            dg = 0.0
            for i in range(n):
                H[i, i] = 1.0
                d[i] = -g[i]
                dg += d[i] * g[i]
        t = 1.0
        if first:
            dn = 0.0
            for i in range(n):
                dn = max(dn, abs(d[i]))
            if dn > 0.1:
                t = 0.1 / dn
        accepted = False
        fn = f
        for _ls in range(40):
            for i in range(n):
                zn[i] = z[i] + t * d[i]
                x[i] = c[i] + r[i] * math.sin(zn[i])
            fn = ta_objective_into(x, W, G, eps2, gx, work)
            nfev += 1
            if fn <= f + 1e-4 * t * dg:
                accepted = True
                break
            t *= 0.5
        if not accepted:
            break
        sy = 0.0
        yy = 0.0
        for i in range(n):
            gn[i] = gx[i] * r[i] * math.cos(zn[i])
            s[i] = zn[i] - z[i]
            y[i] = gn[i] - g[i]
            sy += s[i] * y[i]
            yy += y[i] * y[i]
        if sy > 1e-16:
            if first:
                H[:, :] = 0.0
                for i in range(n):
                    H[i, i] = sy / yy
                first = False
            yHy = 0.0
            for i in range(n):
                acc = 0.0
                for j in range(n):
                    acc += H[i, j] * y[j]
                Hy[i] = acc
                yHy += y[i] * acc
            for i in range(n):
                for j in range(n):
                    H[i, j] += ((sy + yHy) * s[i] * s[j]) / (sy * sy) - (
                        Hy[i] * s[j] + s[i] * Hy[j]
                    ) / sy
        f_old = f
        gmax = 0.0
        for i in range(n):
            z[i] = zn[i]
            g[i] = gn[i]
            gmax = max(gmax, abs(g[i]))
        f = fn
        if f_old - f <= ftol or gmax < gtol:
            break
    for i in range(n):
        x[i] = c[i] + r[i] * math.sin(z[i])
    return x, f, nfev
