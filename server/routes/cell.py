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
    cell = svc.runtime.cell
    control = svc.settings.control
    arms = []
    for arm in cell.arms:
        box = arm.box_or(control.workspace_lo_m, control.workspace_hi_m)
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
                keypoints={k: tuple(float(x) for x in v) for k, v in arm.keypoints.items()},  # type: ignore[misc]
            )
        )
    return CellOut(
        name=cell.name,
        primary=cell.primary.name,
        followers=[a.name for a in cell.followers],
        arms=arms,
    )
