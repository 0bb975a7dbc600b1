"""`/teleop`: the state machine (clutch, e-stop, reset), the primary target and which map
drives which follower."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Path

from server.accounts import Role
from server.audit import AuditAction
from server.routes.deps import AUTH, command, errors, services
from server.schemas import AssignIn, TargetIn, TeleopStateOut
from server.services import Services
from server.validation import NAME_PATTERN

router = APIRouter(prefix="/teleop", tags=["teleop"], dependencies=AUTH)
Svc = Annotated[Services, Depends(services)]
Robot = Annotated[str, Path(pattern=NAME_PATTERN, description="Follower robot name.")]


@router.get("/state", operation_id="get_teleop_state", responses=errors())
def get_state(svc: Svc) -> TeleopStateOut:
    return TeleopStateOut.of(svc.teleop.state())


@router.put(
    "/primary-target",
    operation_id="set_primary_target",
    responses=errors(409, 422),
    dependencies=command(AuditAction.TARGET_SOURCE),
)
def set_primary_target(body: TargetIn, svc: Svc) -> TeleopStateOut:
    """Where the primary gripper should go (primary workspace frame, inside the box)."""
    svc.teleop.set_primary_target(body.position, body.wxyz)
    return TeleopStateOut.of(svc.teleop.state())


@router.post(
    "/engage",
    operation_id="engage",
    responses=errors(409),
    dependencies=command(AuditAction.ENGAGE),
)
def engage(svc: Svc) -> TeleopStateOut:
    """Close the clutch: followers track the primary (refused while e-stopped or faulted)."""
    return TeleopStateOut.of(svc.teleop.engage())


@router.post(
    "/disengage",
    operation_id="disengage",
    responses=errors(409),
    dependencies=command(AuditAction.DISENGAGE),
)
def disengage(svc: Svc) -> TeleopStateOut:
    """Open the clutch: followers hold still."""
    return TeleopStateOut.of(svc.teleop.disengage())


@router.post(
    "/estop",
    operation_id="estop",
    responses=errors(409),
    dependencies=command(AuditAction.ESTOP, Role.OBSERVER),
)
def estop(svc: Svc) -> TeleopStateOut:
    """Emergency stop: every arm stops; only `reset` clears it."""
    return TeleopStateOut.of(svc.teleop.estop())


@router.post(
    "/reset",
    operation_id="reset",
    responses=errors(409),
    dependencies=command(AuditAction.RESET),
)
def reset(svc: Svc) -> TeleopStateOut:
    """Clear the e-stop and any fault (the clutch stays open)."""
    return TeleopStateOut.of(svc.teleop.reset())


@router.put(
    "/followers/{robot}/map",
    operation_id="assign_follower_map",
    responses=errors(404, 409, 422),
    dependencies=command(AuditAction.ASSIGN_MAP),
)
def assign_follower_map(robot: Robot, body: AssignIn, svc: Svc) -> TeleopStateOut:
    """Which map drives follower `robot` (`map_id: null` for none); admission rule applies."""
    return TeleopStateOut.of(svc.teleop.assign_map(robot, body.map_id, force=body.force))
