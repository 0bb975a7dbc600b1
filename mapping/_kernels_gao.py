"""Compiled pieces of DIFF as Gao et al.'s code computes it (`variant="gao"`).

Their code searches each step's rho with scipy's L-BFGS-B (`minimize` from `bound / 10`; the
step's scale beta is fixed by equal bounds, which scipy removes from the problem, so the search
is one-dimensional) with forward-difference gradients (absolute step 1e-8). `mapping.gao`
drives scipy's own L-BFGS-B routine the way `minimize` does; what is compiled here is what
`minimize` would call in Python: their `pos_cost_fun` (numpy's summation order: left to right,
rows of 3, then over the keypoints) and scipy's "2-point" derivative of it, plus the choice of
the step and its application. The arithmetic is the same operation for operation, so results
agree bit for bit with their code wherever numpy's `exp` is the C library's (numpy without
its AVX-512 kernels); `tests/mapping/test_gao.py` checks it against their figures.
"""

from __future__ import annotations

import math

from mapping._kernels import njit
from mapping._lbfgsb import forward_step

_forward_step = njit(forward_step)


@njit
def cost(P, G, c, vb, rho):
    """Gao et al.'s `pos_cost_fun`: mean distance to the goals after the step."""
    K = P.shape[0]
    nr2 = -(rho * rho)
    tot = 0.0
    for i in range(K):
        d0 = P[i, 0] - c[0]
        d1 = P[i, 1] - c[1]
        d2 = P[i, 2] - c[2]
        k = math.exp(nr2 * (d0 * d0 + d1 * d1 + d2 * d2))
        e0 = P[i, 0] + vb[0] * k - G[i, 0]
        e1 = P[i, 1] + vb[1] * k - G[i, 1]
        e2 = P[i, 2] + vb[2] * k - G[i, 2]
        s = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        tot = s if i == 0 else tot + s
    return tot / K


@njit
def cost_and_derivative(P, G, c, vb, x, lo, hi):
    """Cost and scipy's forward-difference derivative at x (bounds lo < hi)."""
    f = cost(P, G, c, vb, x)
    h = _forward_step(x, lo, hi)
    f1 = cost(P, G, c, vb, x + h)
    return f, (f1 - f) / ((x + h) - x)


@njit
def worst_keypoint(P, G):
    """Their choice of step: the keypoint with the largest squared error (first on ties),
    its position and the vector to its goal, and that vector's length."""
    best = -1.0
    m = 0
    for i in range(P.shape[0]):
        e0 = P[i, 0] - G[i, 0]
        e1 = P[i, 1] - G[i, 1]
        e2 = P[i, 2] - G[i, 2]
        e = e0 * e0 + e1 * e1 + e2 * e2
        if e > best:
            best = e
            m = i
    c = P[m].copy()
    v0 = G[m] - c
    return c, v0, math.sqrt(v0[0] * v0[0] + v0[1] * v0[1] + v0[2] * v0[2])


@njit
def apply_step(P, c, vb, rho):
    """`P += exp(-rho^2 |P - c|^2) vb`, in place, as their update computes it."""
    nr2 = -(rho * rho)
    for i in range(P.shape[0]):
        d0 = P[i, 0] - c[0]
        d1 = P[i, 1] - c[1]
        d2 = P[i, 2] - c[2]
        k = math.exp(nr2 * (d0 * d0 + d1 * d1 + d2 * d2))
        P[i, 0] = P[i, 0] + k * vb[0]
        P[i, 1] = P[i, 1] + k * vb[1]
        P[i, 2] = P[i, 2] + k * vb[2]
