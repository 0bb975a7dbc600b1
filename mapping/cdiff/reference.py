"""numpy reference evaluation of the certified map (the compiled kernels are tested against it)."""

from __future__ import annotations

import math

import numpy as np

from mapping import quat


def swirl_numpy(
    Y: np.ndarray, J: np.ndarray | None, sw: np.ndarray
) -> tuple[np.ndarray, np.ndarray | None]:
    """A swirl y -> o + R(theta, w) (y - o) of Y (N, 3) (and J (N, 3, 3) <- DS J), theta =
    theta0 exp(-c_rho D - c_q D^2 - c_z z^2), D = rho^2 - r0^2 (z along w, rho from the
    axis)."""
    o, w, th0, c2s, r02, cz = sw[:3], sw[3:6], sw[6], sw[7], sw[8], sw[9]
    cq = sw[10] if len(sw) > 10 else 0.0
    E = Y - o
    z = E @ w
    rho2 = np.einsum("nj,nj->n", E, E) - z * z
    if len(sw) > 12 and sw[12] > 0:
        th, grad = _hyperbolic_angle(E, z, rho2, sw, J is not None)
    else:
        dl = rho2 - r02
        th = th0 * np.exp(-c2s * dl - cq * dl * dl - cz * z * z)
        if J is not None:
            ar = (c2s + 2.0 * cq * dl)[:, None]
            grad = -2.0 * th[:, None] * (ar * E + (cz - ar) * z[:, None] * w)
    c, s = np.cos(th)[:, None], np.sin(th)[:, None]
    RE = c * E + s * _cross(w, E) + (1 - c) * (E @ w)[:, None] * w
    if J is not None:
        R = (
            c[..., None] * np.eye(3)
            + s[..., None] * quat.skew(w)
            + (1 - c)[..., None] * np.outer(w, w)
        )
        U = _cross(w, RE)
        D = R + U[:, :, None] * grad[:, None, :]
        J = D @ J
    return o + RE, J


def ramp_numpy(t: np.ndarray, edge: float) -> tuple[np.ndarray, np.ndarray]:
    """The hyperbolic profile h(t) and h'(t) (reference of `_kernels_cdiff._ramp`): 1 for
    t <= 0, 0 for t >= 1, slope -1 / (1 - edge) between, with quadratic ends of width edge."""
    s = 1.0 / (1.0 - edge)
    u = 1.0 - t
    h = np.select(
        [t <= 0, t < edge, t <= 1 - edge, t < 1],
        [1.0, 1.0 - 0.5 * s * t * t / edge, 1.0 - s * (t - 0.5 * edge), 0.5 * s * u * u / edge],
        0.0,
    )
    dh = np.select(
        [t <= 0, t < edge, t <= 1 - edge, t < 1], [0.0, -s * t / edge, -s, -s * u / edge], 0.0
    )
    return h, dh


def _hyperbolic_angle(
    E: np.ndarray, z: np.ndarray, rho2: np.ndarray, sw: np.ndarray, want_grad: bool
) -> tuple[np.ndarray, np.ndarray | None]:
    """theta (N,) and grad theta (N, 3) of a hyperbolic swirl at E = y - o (N, 3):
    theta = theta0 h((delta - delta0) / (delta1 - delta0)), delta the distance of (rho, z)
    from (r_c, 0) in the metric |dx| / rho, cosh delta = (|e|^2 + r_c^2) / (2 r_c rho)."""
    w, th0, rc2, d0, d1, edge = sw[3:6], sw[6], sw[8], sw[11], sw[12], sw[13]
    rc = math.sqrt(rc2)
    span = d1 - d0
    rho = np.sqrt(np.maximum(rho2, 0.0))
    on = rho > 1e-12 * rc
    rs = np.where(on, rho, 1.0)
    u = ((rs - rc) ** 2 + z * z) / (2.0 * rc * rs)
    delta = 2.0 * np.arcsinh(np.sqrt(0.5 * u))
    sh = np.sqrt(u * (u + 2.0))
    t = np.where(on, (delta - d0) / span, 1.0)
    h, dh = ramp_numpy(t, edge)
    th = th0 * h
    if not want_grad:
        return th, None
    # grad theta = theta0 h' / span grad cosh(delta) / sinh(delta); near the centre
    # h' / sinh(delta) = -s (delta - delta0) / (edge span sinh(delta)), delta / sinh -> 1
    ratio = np.where(sh > 1e-12, (delta - d0) / np.where(sh > 1e-12, sh, 1.0), 1.0)
    f = np.where(
        t < edge,
        -ratio / ((1.0 - edge) * edge * span * span),
        dh / (span * np.where(sh > 0, sh, 1.0)),
    )
    f = np.where(dh != 0.0, f * th0, 0.0)
    a = f * (rs * rs - rc2 - z * z) / (2.0 * rc * rs**3)
    bz = f * z / (rc * rs) - a * z
    return th, a[:, None] * E + bz[:, None] * w


def position_numpy(
    X: np.ndarray,
    M: np.ndarray,
    b: np.ndarray,
    Sw: np.ndarray,
    C: np.ndarray,
    W: np.ndarray,
    c2: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Positions (N, 3) and Jacobians (N, 3, 3) of X (N, 3): the vectorised reference."""
    Y = X @ M.T + b
    J: np.ndarray = np.broadcast_to(M, (X.shape[0], 3, 3)).copy()
    for sw in Sw:
        Y, Jn = swirl_numpy(Y, J, sw)
        J = Jn  # type: ignore[assignment]
    for s in range(C.shape[0]):
        E = Y[:, None, :] - C[s][None, :, :]  # (N, K, 3)
        k = np.exp(-c2[s] * np.einsum("nkj,nkj->nk", E, E))  # (N, K)
        G = (-2.0 * c2[s]) * k[..., None] * E  # gradients of the kernels (N, K, 3)
        D = np.einsum("ka,nkb->nab", W[s], G)
        J = J + D @ J
        Y = Y + k @ W[s]
    return Y, J


def orientation_numpy(
    X: np.ndarray, Q: np.ndarray, P: np.ndarray, Om: np.ndarray, c2: float, q0: np.ndarray
) -> np.ndarray:
    """Psi(X (N, 3), Q (N, 4)) = exp(omega(X)) (x) q0 (x) Q: the vectorised reference."""
    E = X[:, None, :] - P[None, :, :]
    k = np.exp(-c2 * np.einsum("nkj,nkj->nk", E, E))
    omega = k @ Om
    out = quat.mul(quat.from_rotvec(omega), quat.mul(np.broadcast_to(q0, Q.shape), Q))
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis (broadcasting), without np.cross's per-call overhead."""
    return np.stack(
        [
            a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
            a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
            a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0],
        ],
        axis=-1,
    )
