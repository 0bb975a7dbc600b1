"""Pose the cell's geoms from snapshot joint positions, on the UI's own MjData.

The control loop owns the simulation's MjData; the UI keeps a private one and only runs
forward kinematics on it, so drawing never touches the loop's state.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import mujoco
import numpy as np

from sim.poses import quat_mul_wxyz
from web.errors import UIError
from web.meshes import CellMeshes


@dataclass(frozen=True)
class AssetPoses:
    """World poses of every geom drawn with one asset: positions (N, 3), wxyz (N, 4)."""

    positions: np.ndarray
    wxyz: np.ndarray


def joint_addresses(
    model: mujoco.MjModel, arm: str, joint_names: tuple[str, ...] | list[str]
) -> np.ndarray:
    """qpos addresses of `arm`'s joints, named "{arm}/{joint}" in the model: (n,) int."""
    addresses = []
    for joint in joint_names:
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"{arm}/{joint}")
        if jid < 0:
            raise UIError(f"model: arm {arm!r} has no joint named '{arm}/{joint}'")
        addresses.append(int(model.jnt_qposadr[jid]))
    return np.asarray(addresses, dtype=int)


class CellPoser:
    """Forward kinematics of the model for the joint positions of each arm."""

    def __init__(
        self,
        model: mujoco.MjModel,
        meshes: CellMeshes,
        arm_joints: Mapping[str, tuple[str, ...]],
    ) -> None:
        self._model = model
        self._data = mujoco.MjData(model)
        mujoco.mj_kinematics(model, self._data)
        self._addresses = {arm: joint_addresses(model, arm, j) for arm, j in arm_joints.items()}
        self._by_asset: dict[str, np.ndarray] = {}
        for key in meshes.assets:
            ids = [g.geom_id for g in meshes.geoms if g.asset == key]
            self._by_asset[key] = np.asarray(ids, dtype=int)
        self._drawn = sorted({int(g) for ids in self._by_asset.values() for g in ids})
        self._wxyz = np.zeros((model.ngeom, 4))

    def pose(self, joint_positions: Mapping[str, np.ndarray]) -> dict[str, AssetPoses]:
        """World poses of every drawn geom, grouped by asset, for the given joint positions
        (arms left out keep their last pose)."""
        for arm, q in joint_positions.items():
            adr = self._addresses.get(arm)
            if adr is None:
                continue
            q = np.asarray(q, dtype=float)
            if q.shape != adr.shape:
                raise UIError(
                    f"snapshot: arm {arm!r} reports {q.shape[0] if q.ndim else 0} joint "
                    f"positions, the model has {adr.shape[0]}"
                )
            self._data.qpos[adr] = q
        mujoco.mj_kinematics(self._model, self._data)
        # MuJoCo's conversion, drawn geoms only: a fraction of a vectorised numpy one, and this
        # runs 30 times a second on a thread that shares the GIL with the control loop.
        xmat = self._data.geom_xmat
        wxyz = self._wxyz
        for g in self._drawn:
            mujoco.mju_mat2Quat(wxyz[g], xmat[g])
        out = {}
        for key, ids in self._by_asset.items():
            pos = self._data.geom_xpos[ids].copy()
            q = wxyz[ids]
            q *= np.where(q[:, :1] < 0, -1.0, 1.0)
            out[key] = AssetPoses(positions=pos, wxyz=q)
        return out

    def geom_pose(self, geom_id: int) -> tuple[np.ndarray, np.ndarray]:
        """World pose of one geom at the last `pose` call: position (3,), wxyz (4,)."""
        pos = self._data.geom_xpos[geom_id].copy()
        return pos, mat_to_wxyz(self._data.geom_xmat[geom_id].reshape(3, 3))


def mat_to_wxyz(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (3, 3) or (N, 3, 3) -> unit quaternions wxyz (4,) / (N, 4), w >= 0.

    Shepperd's method, vectorised: each row picks the largest of w, x, y, z as pivot.
    """
    R = np.asarray(R, dtype=float)
    single = R.ndim == 2
    M = R.reshape(-1, 3, 3)
    tr = M[:, 0, 0] + M[:, 1, 1] + M[:, 2, 2]
    diag = np.stack([tr, M[:, 0, 0], M[:, 1, 1], M[:, 2, 2]], axis=1)
    pivot = np.argmax(diag, axis=1)
    q = np.empty((M.shape[0], 4))
    for k in range(4):
        rows = pivot == k
        if not np.any(rows):
            continue
        m = M[rows]
        if k == 0:
            s = 2.0 * np.sqrt(1.0 + tr[rows])
            q[rows] = np.stack(
                [
                    0.25 * s,
                    (m[:, 2, 1] - m[:, 1, 2]) / s,
                    (m[:, 0, 2] - m[:, 2, 0]) / s,
                    (m[:, 1, 0] - m[:, 0, 1]) / s,
                ],
                axis=1,
            )
        elif k == 1:
            s = 2.0 * np.sqrt(1.0 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2])
            q[rows] = np.stack(
                [
                    (m[:, 2, 1] - m[:, 1, 2]) / s,
                    0.25 * s,
                    (m[:, 0, 1] + m[:, 1, 0]) / s,
                    (m[:, 0, 2] + m[:, 2, 0]) / s,
                ],
                axis=1,
            )
        elif k == 2:
            s = 2.0 * np.sqrt(1.0 + m[:, 1, 1] - m[:, 0, 0] - m[:, 2, 2])
            q[rows] = np.stack(
                [
                    (m[:, 0, 2] - m[:, 2, 0]) / s,
                    (m[:, 0, 1] + m[:, 1, 0]) / s,
                    0.25 * s,
                    (m[:, 1, 2] + m[:, 2, 1]) / s,
                ],
                axis=1,
            )
        else:
            s = 2.0 * np.sqrt(1.0 + m[:, 2, 2] - m[:, 0, 0] - m[:, 1, 1])
            q[rows] = np.stack(
                [
                    (m[:, 1, 0] - m[:, 0, 1]) / s,
                    (m[:, 0, 2] + m[:, 2, 0]) / s,
                    (m[:, 1, 2] + m[:, 2, 1]) / s,
                    0.25 * s,
                ],
                axis=1,
            )
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q[0] if single else q


def transform_points(T_a_b: np.ndarray, p_b: np.ndarray) -> np.ndarray:
    """Points (3,) or (..., 3) from frame b into frame a."""
    T = np.asarray(T_a_b, dtype=float)
    p = np.asarray(p_b, dtype=float)
    return p @ T[:3, :3].T + T[:3, 3]


def transform_wxyz(T_a_b: np.ndarray, wxyz_b: np.ndarray) -> np.ndarray:
    """Orientation (4,) wxyz of a frame given in b, expressed in a."""
    q_b = np.asarray(wxyz_b, dtype=float)
    q_a_b = np.empty(4)
    mujoco.mju_mat2Quat(q_a_b, np.ascontiguousarray(np.asarray(T_a_b, dtype=float)[:3, :3]).ravel())
    q = quat_mul_wxyz(q_a_b, q_b / np.linalg.norm(q_b))
    return q if q[0] >= 0 else -q


def invert(T_a_b: np.ndarray) -> np.ndarray:
    """T_b_a from T_a_b (4, 4)."""
    T = np.asarray(T_a_b, dtype=float)
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out
