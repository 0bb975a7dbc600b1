"""`/cell`: the cell replica drives (arms, roles, models, frames, boxes), so a frontend can
draw it."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Depends
from pydantic import BaseModel, Field

from server.routes.deps import AUTH, errors, services
from server.services import Services

router = APIRouter(prefix="/cell", tags=["cell"], dependencies=AUTH)
Svc = Annotated[Services, Depends(services)]


class PoseOut(BaseModel):
    position: tuple[float, float, float] = Field(description="[m], world frame")
    wxyz: tuple[float, float, float, float]


class BoxOut(BaseModel):
    lo: tuple[float, float, float] = Field(description="[m], the arm's workspace frame")
    hi: tuple[float, float, float]


class ReachOut(BaseModel):
    """Where a target's flange may be: within `reach_m` of the shoulder; the flange is
    `flange_behind_tcp_m` behind the target along the tool's z axis."""

    shoulder: tuple[float, float, float] = Field(description="[m], the arm's workspace frame")
    reach_m: float
    flange_behind_tcp_m: float


class ArmOut(BaseModel):
    name: str
    role: Literal["primary", "follower"]
    model: str = Field(description="ur5e, ur3e, or the stem of the user's model file")
    gripper: str
    namespace: str = Field(description="Zenoh / ROS namespace of its driver")
    joint_names: list[str]
    home_q: list[float] = Field(description="[rad]")
    base: PoseOut = Field(description="T_world_base")
    workspace: PoseOut = Field(description="T_world_workspace: the frame of its targets")
    box: BoxOut = Field(description="Its workspace box (its own, or the default)")
    reach: ReachOut = Field(description="Its reach (targets out of it are refused)")
    keypoints: dict[str, tuple[float, float, float]] = Field(
        description="Keypoints the cell file seeds, workspace frame [m]"
    )


class CellOut(BaseModel):
    name: str
    primary: str
    followers: list[str]
    arms: list[ArmOut]


def _pose(T: object) -> PoseOut:
    import numpy as np

    from sim.poses import mat_to_wxyz

    M = np.asarray(T)
    return PoseOut(
        position=tuple(float(v) for v in M[:3, 3]),  # type: ignore[arg-type]
        wxyz=tuple(float(v) for v in mat_to_wxyz(M[:3, :3])),  # type: ignore[arg-type]
    )


@router.get("", operation_id="get_cell", responses=errors())
def get_cell(svc: Svc) -> CellOut:
    """The cell: every arm with its role, model, base and workspace frames and box."""
    import numpy as np

    from server.runtime import loop_config
    from sim.poses import transform_point
    from sim.safety import FLANGE_BEHIND_TCP_M, SHOULDER_HEIGHT_M

    cell = svc.runtime.cell
    control = svc.settings.control
    reach_default = loop_config(svc.settings).reach_m
    arms = []
    for arm in cell.arms:
        box = arm.box_or(control.workspace_lo_m, control.workspace_hi_m)
        # As the controller's own Workspace (sim/core.py): the smaller of the two reaches.
        reach_m = reach_default if arm.reach_m is None else min(reach_default, arm.reach_m)
        height = arm.shoulder_m or SHOULDER_HEIGHT_M
        shoulder = transform_point(np.asarray(arm.T_workspace_base), np.array([0.0, 0.0, height]))
        arms.append(
            ArmOut(
                name=arm.name,
                role=arm.role,
                model=arm.model,
                gripper=arm.gripper,
                namespace=str(arm.namespace),
                joint_names=list(arm.joint_names),
                home_q=[float(v) for v in arm.home_q],
                base=_pose(arm.T_world_base),
                workspace=_pose(arm.T_world_workspace),
                box=BoxOut(lo=box.lo_m, hi=box.hi_m),
                reach=ReachOut(
                    shoulder=tuple(float(v) for v in shoulder),  # type: ignore[arg-type]
                    reach_m=float(reach_m),
                    flange_behind_tcp_m=FLANGE_BEHIND_TCP_M,
                ),
                keypoints={k: tuple(float(x) for x in v) for k, v in arm.keypoints.items()},  # type: ignore[misc]
            )
        )
    return CellOut(
        name=cell.name,
        primary=cell.primary.name,
        followers=[a.name for a in cell.followers],
        arms=arms,
    )
