import mujoco
import numpy as np
import pytest

from web.errors import UIError
from web.meshes import cell_meshes, decimate, primitive_mesh
from web.posing import CellPoser, invert, joint_addresses, transform_points, transform_wxyz


def sphere_mesh(n_lat: int = 60, n_lon: int = 120):
    lat = np.linspace(0, np.pi, n_lat + 1)[1:-1]
    lon = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    la, lo = np.meshgrid(lat, lon, indexing="ij")
    v = np.stack([np.sin(la) * np.cos(lo), np.sin(la) * np.sin(lo), np.cos(la)], -1).reshape(-1, 3)
    v = np.vstack([v, [[0, 0, 1], [0, 0, -1]]])
    top, bottom = len(v) - 2, len(v) - 1
    f = []
    for i in range(n_lat - 2):
        for j in range(n_lon):
            a, b = i * n_lon + j, i * n_lon + (j + 1) % n_lon
            f += [(a, a + n_lon, b + n_lon), (a, b + n_lon, b)]
    last = (n_lat - 2) * n_lon
    for j in range(n_lon):
        f += [(top, j, (j + 1) % n_lon), (bottom, last + (j + 1) % n_lon, last + j)]
    return v, np.array(f)


def test_decimate_keeps_the_shape_within_the_face_budget():
    v, f = sphere_mesh()
    assert f.shape[0] > 10_000
    dv, df = decimate(v, f, 800)
    assert 0.5 * 800 <= df.shape[0] <= 800
    assert df.max() < dv.shape[0] and dv.dtype == np.float32 and df.dtype == np.uint32
    radius = np.linalg.norm(dv, axis=1)
    assert radius.min() > 0.9 and radius.max() <= 1.0 + 1e-6
    np.testing.assert_allclose(dv.min(axis=0), -1, atol=0.1)
    np.testing.assert_allclose(dv.max(axis=0), 1, atol=0.1)


def test_small_meshes_pass_unchanged_and_bad_shapes_are_named():
    v, f = primitive_mesh(mujoco.mjtGeom.mjGEOM_BOX, np.array([1.0, 2.0, 3.0]))
    dv, df = decimate(v, f, 100)
    np.testing.assert_array_equal(df, f)
    np.testing.assert_allclose(np.abs(dv), [[1, 2, 3]] * 8)
    with pytest.raises(UIError, match="mesh"):
        decimate(np.zeros((4, 2)), f, 10)


@pytest.mark.parametrize(
    ("gtype", "size", "extent"),
    [
        (mujoco.mjtGeom.mjGEOM_SPHERE, (0.1, 0, 0), (0.1, 0.1, 0.1)),
        (mujoco.mjtGeom.mjGEOM_CAPSULE, (0.1, 0.2, 0), (0.1, 0.1, 0.3)),
        (mujoco.mjtGeom.mjGEOM_CYLINDER, (0.1, 0.2, 0), (0.1, 0.1, 0.2)),
        (mujoco.mjtGeom.mjGEOM_ELLIPSOID, (0.1, 0.2, 0.3), (0.1, 0.2, 0.3)),
    ],
)
def test_primitives_have_mujoco_extents(gtype, size, extent):
    v, f = primitive_mesh(gtype, np.array(size, dtype=float))
    np.testing.assert_allclose(v.max(axis=0), extent, atol=1e-9)
    np.testing.assert_allclose(v.min(axis=0), -np.array(extent), atol=1e-9)
    assert f.max() < len(v)


MJCF = """
<mujoco>
  <asset>
    <mesh name="tet" vertex="0 0 0  0.1 0 0  0 0.1 0  0 0 0.1"/>
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="1 1 0.1"/>
    <geom name="ghost" type="box" size="0.1 0.1 0.1" rgba="1 1 1 0"/>
    <geom name="hidden" type="box" size="0.1 0.1 0.1" group="3"/>
    <body name="a/base" pos="0 0 0.5">
      <joint name="a/j0" type="hinge" axis="0 0 1"/>
      <geom name="a/link" type="box" size="0.2 0.02 0.02" pos="0.2 0 0" rgba="1 0 0 1"/>
      <geom name="a/tip" type="mesh" mesh="tet" pos="0.4 0 0"/>
    </body>
    <body name="b/base" pos="1 0 0.5">
      <joint name="b/j0" type="hinge" axis="0 0 1"/>
      <geom name="b/link" type="box" size="0.2 0.02 0.02" pos="0.2 0 0" rgba="1 0 0 1"/>
      <geom name="b/tip" type="mesh" mesh="tet" pos="0.4 0 0"/>
    </body>
  </worldbody>
</mujoco>
"""


def test_visible_geoms_share_assets_and_know_what_moves():
    model = mujoco.MjModel.from_xml_string(MJCF)
    meshes = cell_meshes(model)
    names = {g.name: g for g in meshes.geoms}
    assert set(names) == {"a/link", "a/tip", "b/link", "b/tip"}
    assert not names["a/link"].static
    # Planes are drawn as grids (a filled floor is the costliest thing a software
    # renderer can be asked to draw).
    assert [(p.name, p.half_size_m) for p in meshes.planes] == [("floor", (1.0, 1.0))]
    assert names["a/link"].asset == names["b/link"].asset
    assert names["a/tip"].asset == names["b/tip"].asset
    assert len(meshes.assets) == 2


def test_poser_follows_joint_positions():
    model = mujoco.MjModel.from_xml_string(MJCF)
    meshes = cell_meshes(model)
    poser = CellPoser(model, meshes, {"a": ("j0",), "b": ("j0",)})
    key = next(g.asset for g in meshes.geoms if g.name == "a/link")
    poses = poser.pose({"a": np.array([np.pi / 2]), "b": np.array([0.0])})[key]
    # Instances are in geom id order: a/link first, b/link second.
    np.testing.assert_allclose(poses.positions[0], (0.0, 0.2, 0.5), atol=1e-9)
    np.testing.assert_allclose(poses.positions[1], (1.2, 0.0, 0.5), atol=1e-9)
    with pytest.raises(UIError, match="'a' reports 2 joint positions"):
        poser.pose({"a": np.zeros(2)})
    with pytest.raises(UIError, match="no joint named 'a/elbow'"):
        joint_addresses(model, "a", ("elbow",))


def test_paper_cell_meshes_fit_a_small_budget():
    import sim

    cell = sim.paper_cell()
    model = sim.build_model(cell)
    meshes = cell_meshes(model, max_faces=1500)
    assert meshes.n_faces < 40_000
    moving = [g for g in meshes.geoms if not g.static]
    assert len(moving) >= 2 * 7  # every link of both arms, grippers included
    # The two arms are the same robot: their meshes are sent once.
    mesh_assets = {g.asset for g in meshes.geoms if g.asset.startswith("mesh")}
    assert len(mesh_assets) < sum(g.asset.startswith("mesh") for g in meshes.geoms)
    poser = CellPoser(model, meshes, {a.name: a.joint_names for a in cell.arms})
    out = poser.pose({a.name: a.home_q for a in cell.arms})
    assert all(np.all(np.isfinite(p.positions)) for p in out.values())
    # Orientations: the geoms' world rotation matrices, as unit quaternions with w >= 0.
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(5)
    out = poser.pose({a.name: a.home_q + rng.normal(0, 0.5, 6) for a in cell.arms})
    data = mujoco.MjData(model)
    for a in cell.arms:
        data.qpos[joint_addresses(model, a.name, a.joint_names)] = poser._data.qpos[
            joint_addresses(model, a.name, a.joint_names)
        ]
    mujoco.mj_kinematics(model, data)
    for key, ids in poser._by_asset.items():
        want = Rotation.from_matrix(data.geom_xmat[ids].reshape(-1, 3, 3)).as_quat(
            scalar_first=True
        )
        want *= np.where(want[:, :1] < 0, -1.0, 1.0)
        np.testing.assert_allclose(out[key].wxyz, want, atol=1e-9)
        assert np.all(out[key].wxyz[:, 0] >= 0)


def test_frame_helpers_round_trip():
    rng = np.random.default_rng(3)
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = rng.normal(size=3)
    p = rng.normal(size=(5, 3))
    np.testing.assert_allclose(transform_points(invert(T), transform_points(T, p)), p, atol=1e-12)
    q = Rotation.random(random_state=rng).as_quat(scalar_first=True)
    back = transform_wxyz(invert(T), transform_wxyz(T, q))
    assert abs(abs(np.dot(back, q)) - 1) < 1e-12


def test_matrix_to_quaternion_matches_scipy_everywhere():
    from scipy.spatial.transform import Rotation

    from web.posing import mat_to_wxyz

    rng = np.random.default_rng(11)
    rots = Rotation.random(500, random_state=rng)
    # Include the pivots' edge cases: half turns about each axis and the identity.
    extra = Rotation.from_rotvec(np.pi * np.eye(3))
    mats = np.concatenate([rots.as_matrix(), extra.as_matrix(), np.eye(3)[None]])
    q = mat_to_wxyz(mats)
    ref = Rotation.from_matrix(mats).as_quat(scalar_first=True)
    assert np.all(np.abs(np.abs(np.sum(q * ref, axis=1)) - 1) < 1e-12)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(mat_to_wxyz(np.eye(3)), (1, 0, 0, 0))
