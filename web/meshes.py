"""Triangle meshes of the cell's visual geoms, taken from a compiled MjModel.

Mesh geoms use the model's own vertices (MuJoCo stores them in the geom frame), cut down by
vertex clustering to at most `max_faces` triangles so a headless browser gets the whole cell
in seconds; primitives (box, sphere, capsule, cylinder, ellipsoid, plane) are tessellated.
Geoms that share a mesh (two arms of the same model) share one `MeshAsset`, so each mesh is
sent to the browser once and drawn as instances.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import mujoco
import numpy as np

from web.errors import UIError

VISIBLE_GROUPS: tuple[int, ...] = (0, 1, 2)
"""Geom groups MuJoCo's own viewer shows by default (collision geoms usually sit in 3)."""

PLANE_HALF_EXTENT_M = 1.5
"""Half size drawn for an infinite plane (MuJoCo plane size 0) [m]."""


@dataclass(frozen=True)
class MeshAsset:
    """One distinct triangle mesh: vertices (V, 3) float32 [m] in the geom frame, faces
    (F, 3) uint32, rgb (3,) uint8, opacity in (0, 1]; key: what makes it distinct."""

    key: str
    vertices: np.ndarray
    faces: np.ndarray
    rgb: tuple[int, int, int]
    opacity: float


@dataclass(frozen=True)
class VisualGeom:
    """A geom to draw: its id in the model, its name, its asset key, whether it moves."""

    geom_id: int
    name: str
    asset: str
    static: bool


@dataclass(frozen=True)
class PlaneGeom:
    """A plane geom, drawn as a grid: a filled floor covering the whole view costs a
    software-rendered browser ~10x its frame rate. half_size_m: (2,) [m]."""

    geom_id: int
    name: str
    half_size_m: tuple[float, float]


@dataclass(frozen=True)
class CellMeshes:
    """Everything to draw: distinct assets, the geoms that use them, and the planes."""

    assets: dict[str, MeshAsset]
    geoms: tuple[VisualGeom, ...]
    planes: tuple[PlaneGeom, ...] = ()

    @property
    def n_faces(self) -> int:
        return sum(int(a.faces.shape[0]) for a in self.assets.values())


def decimate(
    vertices: np.ndarray, faces: np.ndarray, max_faces: int
) -> tuple[np.ndarray, np.ndarray]:
    """Vertex clustering: snap vertices to a cubic grid, merge each cell's vertices into
    their mean and drop the triangles that collapse. The grid is refined by bisection on its
    cell size until at most `max_faces` triangles remain (and as many as possible).

    vertices (V, 3), faces (F, 3) -> (V', 3) float32, (F', 3) uint32 with F' <= max_faces.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise UIError(f"mesh: need vertices (V, 3) and faces (F, 3), got {v.shape}, {f.shape}")
    if f.shape[0] <= max_faces:
        return v.astype(np.float32), f.astype(np.uint32)
    extent = float(np.max(v.max(axis=0) - v.min(axis=0)))
    if extent <= 0:
        return v[:1].astype(np.float32), np.zeros((0, 3), dtype=np.uint32)
    fine, coarse = extent / 2000.0, extent
    best = _cluster(v, f, coarse)
    for _ in range(14):
        cell = float(np.sqrt(fine * coarse))
        candidate = _cluster(v, f, cell)
        if candidate[1].shape[0] <= max_faces:
            best, coarse = candidate, cell
        else:
            fine = cell
        if best[1].shape[0] >= 0.85 * max_faces:
            break
    return best[0].astype(np.float32), best[1].astype(np.uint32)


def _cluster(v: np.ndarray, f: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    cells = np.floor((v - v.min(axis=0)) / cell).astype(np.int64)
    dims = cells.max(axis=0) + 1
    # One integer per grid cell: np.unique on a 1-D key is far faster than on rows.
    keys = cells[:, 0] + dims[0] * (cells[:, 1] + dims[1] * cells[:, 2])
    _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    centres = np.zeros((counts.size, 3))
    np.add.at(centres, inverse, v)
    centres /= counts[:, None]
    g = inverse[f]
    keep = (g[:, 0] != g[:, 1]) & (g[:, 1] != g[:, 2]) & (g[:, 0] != g[:, 2])
    g = g[keep]
    if g.size:
        # Two triangles over the same three clusters are one surface seen twice.
        s = np.sort(g, axis=1)
        n = np.int64(counts.size)
        _, first = np.unique((s[:, 0] * n + s[:, 1]) * n + s[:, 2], return_index=True)
        g = g[np.sort(first)]
    used, remap = np.unique(g.ravel(), return_inverse=True)
    return centres[used], remap.reshape(-1, 3)


def primitive_mesh(geom_type: int, size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tessellate a MuJoCo primitive of `size` (MuJoCo's geom_size semantics) in its frame."""
    sx, sy, sz = (float(s) for s in size)
    if geom_type == mujoco.mjtGeom.mjGEOM_BOX:
        return _box(sx, sy, sz)
    if geom_type == mujoco.mjtGeom.mjGEOM_PLANE:
        hx = sx if sx > 0 else PLANE_HALF_EXTENT_M
        hy = sy if sy > 0 else PLANE_HALF_EXTENT_M
        v, f = _box(hx, hy, 0.001)
        v[:, 2] -= 0.001
        return v, f
    if geom_type == mujoco.mjtGeom.mjGEOM_SPHERE:
        return _ellipsoid(sx, sx, sx)
    if geom_type == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
        return _ellipsoid(sx, sy, sz)
    if geom_type == mujoco.mjtGeom.mjGEOM_CYLINDER:
        return _capsule(sx, sy, 0.0)
    if geom_type == mujoco.mjtGeom.mjGEOM_CAPSULE:
        return _capsule(sx, sy, sx)
    raise UIError(f"geom type {geom_type}: cannot tessellate")


def _box(hx: float, hy: float, hz: float) -> tuple[np.ndarray, np.ndarray]:
    corners = np.array(
        [[x, y, z] for x in (-hx, hx) for y in (-hy, hy) for z in (-hz, hz)], dtype=np.float64
    )
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = []
    for a, b, c, d in quads:
        faces += [(a, b, c), (a, c, d)]
    return corners, np.array(faces, dtype=np.int64)


def _ellipsoid(rx: float, ry: float, rz: float, n_lat: int = 10, n_lon: int = 16):
    lat = np.linspace(0, np.pi, n_lat + 1)
    lon = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    la, lo = np.meshgrid(lat, lon, indexing="ij")
    v = np.stack(
        [rx * np.sin(la) * np.cos(lo), ry * np.sin(la) * np.sin(lo), rz * np.cos(la)], axis=-1
    ).reshape(-1, 3)
    faces = []
    for i in range(n_lat):
        for j in range(n_lon):
            a, b = i * n_lon + j, i * n_lon + (j + 1) % n_lon
            c, d = a + n_lon, b + n_lon
            faces += [(a, c, d), (a, d, b)]
    f = np.array(faces, dtype=np.int64)
    # The poles are repeated vertices: merging them removes slivers.
    return _merge_duplicates(v, f)


def _capsule(radius: float, half_length: float, cap: float, n: int = 16):
    ring = np.linspace(0, 2 * np.pi, n, endpoint=False)
    rings = []
    heights = [-half_length, half_length]
    if cap > 0:
        angles = np.linspace(0, np.pi / 2, 4)[1:]
        heights = [-half_length - cap * np.sin(a) for a in angles[::-1]] + heights
        heights += [half_length + cap * np.sin(a) for a in angles]
        radii = [radius * np.cos(a) for a in angles[::-1]] + [radius, radius]
        radii += [radius * np.cos(a) for a in angles]
    else:
        radii = [radius, radius]
    for h, r in zip(heights, radii, strict=False):
        rings.append(np.stack([r * np.cos(ring), r * np.sin(ring), np.full(n, h)], axis=-1))
    v = np.concatenate([*rings, np.array([[0, 0, heights[0]], [0, 0, heights[-1]]])])
    faces = []
    for i in range(len(rings) - 1):
        for j in range(n):
            a, b = i * n + j, i * n + (j + 1) % n
            faces += [(a, b + n, a + n), (a, b, b + n)]
    bottom, top = len(rings) * n, len(rings) * n + 1
    last = (len(rings) - 1) * n
    for j in range(n):
        faces.append((bottom, (j + 1) % n, j))
        faces.append((top, last + j, last + (j + 1) % n))
    return v, np.array(faces, dtype=np.int64)


def _merge_duplicates(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    uniq, inverse = np.unique(np.round(v, 9), axis=0, return_inverse=True)
    g = inverse.ravel()[f]
    keep = (g[:, 0] != g[:, 1]) & (g[:, 1] != g[:, 2]) & (g[:, 0] != g[:, 2])
    return uniq, g[keep]


def cell_meshes(
    model: mujoco.MjModel, *, max_faces: int = 1500, groups: tuple[int, ...] = VISIBLE_GROUPS
) -> CellMeshes:
    """The visible geoms of `model` (in `groups`, not fully transparent) and their assets."""
    assets: dict[str, MeshAsset] = {}
    geoms: list[VisualGeom] = []
    planes: list[PlaneGeom] = []
    for gid in range(model.ngeom):
        rgba = np.asarray(model.geom_rgba[gid], dtype=float)
        if int(model.geom_group[gid]) not in groups or rgba[3] <= 0:
            continue
        gtype = int(model.geom_type[gid])
        if gtype == mujoco.mjtGeom.mjGEOM_PLANE:
            sx, sy = (float(v) for v in model.geom_size[gid][:2])
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, gid) or f"geom{gid}"
            planes.append(
                PlaneGeom(
                    gid,
                    name,
                    (sx if sx > 0 else PLANE_HALF_EXTENT_M, sy if sy > 0 else PLANE_HALF_EXTENT_M),
                )
            )
            continue
        mat = int(model.geom_matid[gid])
        if mat >= 0 and np.allclose(rgba, (0.5, 0.5, 0.5, 1.0)):
            # An untinted geom with a material takes the material's colour.
            rgba = np.asarray(model.mat_rgba[mat], dtype=float)
        rgb = tuple(round(c * 255) for c in np.clip(rgba[:3], 0, 1))
        opacity = float(np.clip(rgba[3], 0.05, 1.0))
        if gtype == mujoco.mjtGeom.mjGEOM_MESH:
            mesh_id = int(model.geom_dataid[gid])
            v0, nv = int(model.mesh_vertadr[mesh_id]), int(model.mesh_vertnum[mesh_id])
            f0, nf = int(model.mesh_faceadr[mesh_id]), int(model.mesh_facenum[mesh_id])
            verts = model.mesh_vert[v0 : v0 + nv]
            faces = model.mesh_face[f0 : f0 + nf]
            # Attached copies of one robot carry equal meshes under different ids: key by
            # content so each is decimated and sent once.
            digest = hashlib.blake2b(verts.tobytes() + faces.tobytes(), digest_size=8)
            key = f"mesh{digest.hexdigest()}:{rgb}:{opacity:.2f}"
            if key not in assets:
                verts, faces = decimate(verts, faces, max_faces)
                assets[key] = MeshAsset(key, verts, faces, rgb, opacity)
        elif gtype in _PRIMITIVES:
            size = np.asarray(model.geom_size[gid], dtype=float)
            key = f"prim{gtype}:{np.round(size, 5).tolist()}:{rgb}:{opacity:.2f}"
            if key not in assets:
                verts, faces = primitive_mesh(gtype, size)
                assets[key] = MeshAsset(
                    key, verts.astype(np.float32), faces.astype(np.uint32), rgb, opacity
                )
        else:
            continue  # heightfields, SDFs: not part of the cell
        body = int(model.geom_bodyid[gid])
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, gid) or f"geom{gid}"
        geoms.append(VisualGeom(gid, name, key, static=_is_static(model, body)))
    return CellMeshes(assets=assets, geoms=tuple(geoms), planes=tuple(planes))


_PRIMITIVES = {
    int(mujoco.mjtGeom.mjGEOM_PLANE),
    int(mujoco.mjtGeom.mjGEOM_SPHERE),
    int(mujoco.mjtGeom.mjGEOM_CAPSULE),
    int(mujoco.mjtGeom.mjGEOM_ELLIPSOID),
    int(mujoco.mjtGeom.mjGEOM_CYLINDER),
    int(mujoco.mjtGeom.mjGEOM_BOX),
}


def _is_static(model: mujoco.MjModel, body: int) -> bool:
    """A body welded to the world through every ancestor never moves."""
    while body != 0:
        if int(model.body_jntnum[body]) > 0 or int(model.body_mocapid[body]) >= 0:
            return False
        body = int(model.body_parentid[body])
    return True
