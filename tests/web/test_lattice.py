import numpy as np
import pytest

from web.errors import UIError
from web.lattice import gradient_colors, grid_segments, local_gradient, warped_lattice


class AffineMap:
    """p -> A p + b (gradient = largest singular value of A everywhere)."""

    def __init__(self, A, b):
        self.A, self.b = np.asarray(A, float), np.asarray(b, float)

    def position(self, p):
        return np.asarray(p) @ self.A.T + self.b

    def jacobian(self, p):
        p = np.asarray(p)
        return np.broadcast_to(self.A, (*p.shape[:-1], 3, 3)).copy()


class SteepBump:
    """Identity plus a narrow bump in x around c: steep near c, flat far away."""

    def __init__(self, c, rho, amp):
        self.c, self.rho, self.amp = np.asarray(c, float), rho, amp

    def _k(self, p):
        d = np.asarray(p) - self.c
        return np.exp(-(self.rho**2) * np.sum(d * d, axis=-1))

    def position(self, p):
        p = np.asarray(p, float)
        out = p.copy()
        out[..., 0] += self.amp * self._k(p)
        return out

    def jacobian(self, p):
        p = np.asarray(p, float)
        J = np.broadcast_to(np.eye(3), (*p.shape[:-1], 3, 3)).copy()
        grad_k = -2 * self.rho**2 * (p - self.c) * self._k(p)[..., None]
        J[..., 0, :] += self.amp * grad_k
        return J


def test_grid_segments_cover_every_edge_of_the_grid():
    seg = grid_segments((0, 0, 0), (1, 2, 3), 1.0, subdivisions=1)
    nx, ny, nz = 2, 3, 4
    edges = (nx - 1) * ny * nz + nx * (ny - 1) * nz + nx * ny * (nz - 1)
    assert seg.shape == (edges, 2, 3)
    lengths = np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1)
    np.testing.assert_allclose(lengths, 1.0)
    assert seg.min() == 0 and np.allclose(seg.reshape(-1, 3).max(axis=0), (1, 2, 3))


def test_subdivisions_split_edges_without_gaps():
    seg = grid_segments((0, 0, 0), (0.2, 0.2, 0.2), 0.1, subdivisions=4)
    coarse = grid_segments((0, 0, 0), (0.2, 0.2, 0.2), 0.1, subdivisions=1)
    assert seg.shape[0] == 4 * coarse.shape[0]
    np.testing.assert_allclose(np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1), 0.025)


def test_affine_lattice_is_the_image_with_uniform_gradient():
    rng = np.random.default_rng(7)
    A = np.diag([2.0, 1.0, 0.5]) @ np.linalg.qr(rng.normal(size=(3, 3)))[0]
    m = AffineMap(A, (0.1, 0.2, 0.3))
    lat = warped_lattice(m, (0.2, -0.2, 0.85), (1.0, 0.8, 1.45), 0.2, subdivisions=2)
    src = grid_segments((0.2, -0.2, 0.85), (1.0, 0.8, 1.45), 0.2, subdivisions=2)
    np.testing.assert_allclose(lat.segments, m.position(src), atol=1e-12)
    np.testing.assert_allclose(lat.gradient, 2.0, rtol=1e-9)
    assert lat.max_gradient == pytest.approx(2.0)
    assert lat.colors.shape == (*lat.segments.shape[:2], 3) and lat.colors.dtype == np.uint8


def test_steep_region_is_coloured_red_and_flat_region_green():
    m = SteepBump(c=(0.6, 0.3, 1.15), rho=20.0, amp=1.0)
    lat = warped_lattice(m, (0.2, -0.2, 0.85), (1.0, 0.8, 1.45), 0.05, gradient_cap=10.0)
    steep = np.argmax(lat.gradient)
    flat = np.argmin(lat.gradient)
    assert lat.gradient[steep] > 5 and lat.gradient[flat] == pytest.approx(1.0, abs=1e-6)
    r, g, _ = lat.colors[steep, 0].astype(int)
    assert r > g
    r, g, _ = lat.colors[flat, 0].astype(int)
    assert g > r


def test_colour_scale_ends_and_broken_values():
    c = gradient_colors(np.array([0.5, 1.0, 50.0, 500.0, np.nan, np.inf]), cap=50.0)
    assert tuple(c[0]) == tuple(c[1])  # contraction is not steep
    assert c[2, 0] == 240 and c[2, 1] == 20  # red at the cap
    assert tuple(c[3]) == tuple(c[2])  # clipped above it
    assert tuple(c[4]) == (255, 0, 255) and tuple(c[5]) == (255, 0, 255)


def test_local_gradient_of_non_finite_jacobian_is_inf():
    J = np.stack([np.eye(3) * 3, np.full((3, 3), np.nan)])
    np.testing.assert_allclose(local_gradient(J), [3.0, np.inf])


def test_bad_box_and_bad_map_are_named():
    with pytest.raises(UIError, match="lattice box"):
        grid_segments((0, 0, 0), (0, 1, 1), 0.1)
    with pytest.raises(UIError, match="spacing_m"):
        grid_segments((0, 0, 0), (1, 1, 1), 0.0)

    class Broken(AffineMap):
        def position(self, p):
            return np.zeros((1, 3))

    with pytest.raises(UIError, match=r"map\.position"):
        warped_lattice(Broken(np.eye(3), (0, 0, 0)), (0, 0, 0), (1, 1, 1), 0.5)
