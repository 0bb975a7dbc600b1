"""Pose the cell's geoms from snapshot joint positions, on the UI's own MjData.

The control loop owns the simulation's MjData; the UI keeps a private one and only runs
forward kinematics on it, so drawing never touches the loop's state.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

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
        out = {}
        for key, ids in self._by_asset.items():
            pos = self._data.geom_xpos[ids].copy()
            mats = self._data.geom_xmat[ids].reshape(-1, 3, 3)
            wxyz = Rotation.from_matrix(mats).as_quat(scalar_first=True)
            out[key] = AssetPoses(positions=pos, wxyz=wxyz)
        return out

    def geom_pose(self, geom_id: int) -> tuple[np.ndarray, np.ndarray]:
        """World pose of one geom at the last `pose` call: position (3,), wxyz (4,)."""
        pos = self._data.geom_xpos[geom_id].copy()
        wxyz = Rotation.from_matrix(self._data.geom_xmat[geom_id].reshape(3, 3)).as_quat(
            scalar_first=True
        )
        return pos, wxyz


def transform_points(T_a_b: np.ndarray, p_b: np.ndarray) -> np.ndarray:
    """Points (3,) or (..., 3) from frame b into frame a."""
    T = np.asarray(T_a_b, dtype=float)
    p = np.asarray(p_b, dtype=float)
    return p @ T[:3, :3].T + T[:3, 3]


def transform_wxyz(T_a_b: np.ndarray, wxyz_b: np.ndarray) -> np.ndarray:
    """Orientation (4,) wxyz of a frame given in b, expressed in a."""
    R_ab = Rotation.from_matrix(np.asarray(T_a_b, dtype=float)[:3, :3])
    q = R_ab * Rotation.from_quat(np.asarray(wxyz_b, dtype=float), scalar_first=True)
    return q.as_quat(scalar_first=True)


def invert(T_a_b: np.ndarray) -> np.ndarray:
    """T_b_a from T_a_b (4, 4)."""
    T = np.asarray(T_a_b, dtype=float)
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out
