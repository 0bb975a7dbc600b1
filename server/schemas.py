"""Request and response bodies of the REST API (field names are a contract; see docs/api.md).

Shapes are checked here (lengths, finiteness); meaning (unit quaternions, names, the box) in
the services, which the UI calls too. What JSON Schema cannot state is declared in the schema
as an `x-replica-*` extension (docs/api.md, "Rules JSON Schema cannot state"), so a client
reading /openapi.json knows every rule the server applies to a body.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, TypeAdapter, WithJsonSchema

from mapping import METHODS
from server.records import Keypoint, MapRecord, Pose, RobotState, TeleopState, Workspace
from server.validation import MAX_ABS_POSITION_M, NAME_PATTERN, QUAT_NORM_TOLERANCE

# Rules beyond JSON Schema, as OpenAPI extension keywords (their values are the parameters).
UNIT_NORM = "x-replica-unit-norm"  # on [w, x, y, z]: |norm - 1| <= value
RIGID = "x-replica-rigid"  # on a 4x4: rotation block R with |R^T R - I| <= value, det R > 0
PRINCIPAL_POINT = "x-replica-principal-point"  # on a camera: 0 < cx < width, 0 < cy < height
DISTINCT = "x-replica-distinct"  # on an object: these properties differ
OPTIONS_OF = "x-replica-options-of"  # on options: the named method's keyword options only
EQUALS_PATH = "x-replica-equals-path"  # on a body property: equals this path parameter
SAME_PRESENCE = "x-replica-same-presence"  # on an array of objects: each property in all or none
IN_BOX = "x-replica-in-box"  # on a position: inside that role's arm box (GET /api/v1/cell)
SHOWS_TAGS = "x-replica-shows-tags"  # on a capture form: its frames show a usable tag
RIGID_ATOL = 1e-4  # as sim.capture.validate_rigid

Coord = Annotated[float, Field(allow_inf_nan=False, ge=-MAX_ABS_POSITION_M, le=MAX_ABS_POSITION_M)]
# A unit quaternion's components lie in [-1, 1] (plus the norm tolerance the services allow).
Component = Annotated[
    float,
    Field(allow_inf_nan=False, ge=-1 - QUAT_NORM_TOLERANCE, le=1 + QUAT_NORM_TOLERANCE),
]
Finite = Annotated[float, Field(allow_inf_nan=False, ge=-1e6, le=1e6)]
Position = Annotated[list[Coord], Field(min_length=3, max_length=3, examples=[[0.5, 0.2, 1.2]])]
Wxyz = Annotated[
    list[Component],
    Field(
        min_length=4,
        max_length=4,
        examples=[[1.0, 0, 0, 0]],
        json_schema_extra={UNIT_NORM: QUAT_NORM_TOLERANCE},
    ),
]
Vector3 = Annotated[list[Finite], Field(min_length=3, max_length=3, examples=[[0.1, 0, 0]])]
Name = Annotated[str, Field(pattern=NAME_PATTERN, examples=["left"])]

# Matrices as far as JSON Schema can say: fixed shapes, the constant entries fixed, ranges.
# What it cannot say (a rotation's orthonormality, a quaternion's unit norm, a principal point
# inside the image) the services check and refuse with 422 naming the field.
Num = Annotated[float, Field(allow_inf_nan=False, ge=-1e6, le=1e6)]
# The principal point lies strictly inside the image (its upper bound is the x- extension).
Pixels = Annotated[float, Field(allow_inf_nan=False, gt=0, lt=20000)]
Focal = Annotated[float, Field(allow_inf_nan=False, gt=0, le=1e6)]
Zero = Literal[0]
One = Literal[1]
# K: [[fx, s, cx], [0, fy, cy], [0, 0, 1]], or the same 9 numbers row-major.
Intrinsics = (
    tuple[tuple[Focal, Num, Pixels], tuple[Zero, Focal, Pixels], tuple[Zero, Zero, One]]
    | tuple[Focal, Num, Pixels, Zero, Focal, Pixels, Zero, Zero, One]
)
Unit = Annotated[float, Field(allow_inf_nan=False, ge=-1, le=1)]
# T: [[R | t], [0, 0, 0, 1]] with every rotation entry in [-1, 1] and t within 100 m.
RigidRow = tuple[Unit, Unit, Unit, Coord]
Rigid = tuple[RigidRow, RigidRow, RigidRow, tuple[Zero, Zero, Zero, One]]
# OpenCV distortion: 0, 4, 5, 8, 12 or 14 coefficients.
Distortion = (
    Annotated[list[Num], Field(min_length=0, max_length=0)]
    | Annotated[list[Num], Field(min_length=4, max_length=5)]
    | Annotated[list[Num], Field(min_length=8, max_length=8)]
    | Annotated[list[Num], Field(min_length=12, max_length=12)]
    | Annotated[list[Num], Field(min_length=14, max_length=14)]
)


def documented_as(shape: Any, **extensions: Any) -> Any:
    """Accept any JSON list but document `shape` (and `x-replica-*` extensions): the
    service's own check then names the problem in words ("3x3", "focal lengths", "principal
    point") a union error cannot."""
    return WithJsonSchema({**TypeAdapter(shape).json_schema(), **extensions})


IntrinsicsIn = Annotated[list[Any], documented_as(Intrinsics)]
RigidIn = Annotated[list[Any], documented_as(Rigid, **{RIGID: RIGID_ATOL})]
DistortionIn = Annotated[list[Num], documented_as(Distortion)]


def _whole(value: Any) -> Any:
    # JSON Schema's integer is any whole number (1280.0 too); strict pydantic takes only 1280.
    if isinstance(value, float) and value.is_integer():
        return int(value)
    return value


MAX_JSON_INT = 2**53 - 1  # the largest integer every JSON reader holds exactly

# An integer as JSON Schema means it (strings and booleans still refused).
WholeInt = Annotated[int, BeforeValidator(_whole)]
# An image side [px], bounds inside the validator so that they reach the schema even when the
# type is made optional (`WholeInt | None` with Field bounds documents them as "gt"/"le").
ImageSide = Annotated[int, Field(gt=0, le=20000), BeforeValidator(_whole)]

# AprilTag 36h11 ids 0..586, written as JSON object keys.
TAG_ID_PATTERN = r"^(?:[0-9]|[1-9][0-9]|[1-4][0-9]{2}|5[0-7][0-9]|58[0-6])$"

_STRICT = ConfigDict(extra="forbid", strict=True)


class ErrorDetail(BaseModel):
    code: str = Field(examples=["not_found"])
    message: str = Field(examples=["workspace 'left' does not exist"])
    field: str | None = Field(None, examples=["name"])


class ErrorBody(BaseModel):
    error: ErrorDetail


# workspaces ---------------------------------------------------------------------------------
class KeypointIn(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={"examples": [{"position": [0.5, 0.2, 1.2], "source": "manual"}]},
    )
    position: Position = Field(description="Position [m] in the workspace frame.")
    wxyz: Wxyz | None = Field(None, description="Orientation, unit quaternion (w, x, y, z).")
    source: Literal["manual", "apriltag"] = "manual"


class NamedKeypointIn(KeypointIn):
    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={
            "examples": [{"name": "red", "position": [0.5, 0.2, 1.2], "source": "manual"}]
        },
    )
    name: Name = Field(description="Keypoints correspond across workspaces by this name.")


class KeypointOut(BaseModel):
    name: str
    position: list[float]
    wxyz: list[float] | None
    source: Literal["manual", "apriltag"]
    updated_at: float = Field(description="UNIX time [s] of the last change.")

    @classmethod
    def of(cls, k: Keypoint) -> KeypointOut:
        return cls(
            name=k.name,
            position=list(k.position),
            wxyz=None if k.wxyz is None else list(k.wxyz),
            source=k.source,
            updated_at=k.updated_at,
        )


class WorkspaceIn(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={
            "examples": [
                {
                    "name": "left",
                    "robot": "left_arm",
                    "frame": "world",
                    "keypoints": [
                        {"name": "red", "position": [0.79, 0.48, 1.02], "source": "manual"},
                        {"name": "blue", "position": [0.55, 0.16, 1.22], "wxyz": None},
                    ],
                }
            ]
        },
    )
    name: Name
    robot: Name = Field(description="The robot this workspace belongs to.")
    frame: Name = Field("world", description="Frame the keypoint positions are given in.")
    keypoints: list[NamedKeypointIn] = Field(default_factory=list, max_length=1000)


class WorkspaceOut(BaseModel):
    name: str
    robot: str
    frame: str
    keypoints: list[KeypointOut]
    revision: int = Field(description="Grows with every keypoint change.")
    created_at: float
    updated_at: float

    @classmethod
    def of(cls, ws: Workspace) -> WorkspaceOut:
        return cls(
            name=ws.name,
            robot=ws.robot,
            frame=ws.frame,
            keypoints=[KeypointOut.of(k) for k in ws.keypoints],
            revision=ws.revision,
            created_at=ws.created_at,
            updated_at=ws.updated_at,
        )


class WorkspaceList(BaseModel):
    workspaces: list[WorkspaceOut]


# maps ---------------------------------------------------------------------------------------
class MapIn(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={
            "examples": [
                {"primary": "left", "follower": "right", "method": "tadiff", "options": {}}
            ],
            DISTINCT: ["primary", "follower"],
        },
    )
    primary: Name = Field(description="Workspace of the primary robot (the map's source).")
    follower: Name = Field(description="Workspace of the follower robot (the map's target).")
    method: Annotated[
        str | None,
        WithJsonSchema({"anyOf": [{"enum": list(METHODS)}, {"type": "null"}]}),
    ] = Field(
        None, max_length=32, description="Fitting method; the server's default_method if null."
    )
    options: dict[str, Any] = Field(
        default_factory=dict,
        description="Keyword options of the method's fit (docs/api.md); others are refused.",
        json_schema_extra={OPTIONS_OF: "method"},
    )


class MapOut(BaseModel):
    id: int
    primary: str
    follower: str
    method: str
    options: dict[str, Any]
    keypoints: list[str] = Field(description="Shared keypoint names the map was fitted from.")
    orientation: bool = Field(description="Whether orientations were fitted too.")
    report: dict[str, Any] = Field(description="Fit report: errors [m], iterations, ...")
    quality: dict[str, Any] = Field(description="max_gradient, min_det, folds, ... over the box.")
    stale: bool = Field(description="Keypoints changed since the fit: refit to clear.")
    created_at: float
    updated_at: float

    @classmethod
    def of(cls, r: MapRecord) -> MapOut:
        return cls(
            id=r.id,
            primary=r.primary,
            follower=r.follower,
            method=r.method,
            options=dict(r.options),
            keypoints=list(r.keypoints),
            orientation=r.orientation,
            report=dict(r.report),
            quality=dict(r.quality),
            stale=r.stale,
            created_at=r.created_at,
            updated_at=r.updated_at,
        )


class MapList(BaseModel):
    maps: list[MapOut]


class PoseIn(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={"examples": [{"position": [0.6, 0.3, 1.1], "wxyz": [1, 0, 0, 0]}]},
    )
    position: Position
    wxyz: Wxyz | None = None
    velocity: Vector3 | None = Field(None, description="Primary linear velocity [m/s].")


class EvaluateOne(PoseIn):
    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={"examples": [{"position": [0.6, 0.3, 1.1], "wxyz": [1, 0, 0, 0]}]},
    )
    jacobian: bool = Field(False, description="Also return the 3x3 position Jacobian.")


class EvaluateBatch(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={"examples": [{"poses": [{"position": [0.6, 0.3, 1.1]}]}]},
    )
    poses: list[PoseIn] = Field(
        min_length=1,
        max_length=10_000,
        json_schema_extra={SAME_PRESENCE: ["wxyz", "velocity"]},
        description="wxyz and velocity: given (not null) for every pose or for none.",
    )
    jacobian: bool = False


class PoseOut(BaseModel):
    position: list[float]
    wxyz: list[float] | None = None
    velocity: list[float] | None = None
    jacobian: list[list[float]] | None = None


class PoseBatchOut(BaseModel):
    poses: list[PoseOut]


# teleop -------------------------------------------------------------------------------------
class TargetIn(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={"examples": [{"position": [0.6, 0.3, 1.1], "wxyz": [1, 0, 0, 0]}]},
    )
    position: Position = Field(
        description="[m], primary workspace frame: inside the primary arm's box (GET "
        "/api/v1/cell, `box.lo` .. `box.hi`, bounds included) and within its `reach`.",
        json_schema_extra={IN_BOX: "primary"},
    )
    wxyz: Wxyz | None = None


class AssignIn(BaseModel):
    model_config = ConfigDict(
        extra="forbid", strict=True, json_schema_extra={"examples": [{"map_id": 1}]}
    )
    # Bounded (SQLite integers are 64-bit: a larger one was a 500) to JSON's safe integers,
    # where a float compares exactly (a generator's 2**62 + 95 passed as "<= 2**62"); a whole
    # number is an integer, as JSON Schema says (255.0).
    map_id: Annotated[int, Field(ge=1, le=MAX_JSON_INT), BeforeValidator(_whole)] | None = Field(
        description="Map that drives this follower; null for none."
    )
    force: bool = Field(False, description="Accept a map steeper than control.max_gradient.")


class PoseValue(BaseModel):
    position: list[float]
    wxyz: list[float] | None

    @classmethod
    def of(cls, p: Pose | None) -> PoseValue | None:
        if p is None:
            return None
        return cls(position=list(p.position), wxyz=None if p.wxyz is None else list(p.wxyz))


class LoopOut(BaseModel):
    rate_hz: float
    tick_p99_ms: float
    deadline_misses: int


class RobotOut(BaseModel):
    role: Literal["primary", "follower"]
    map_id: int | None
    target: PoseValue | None
    actual: PoseValue | None
    joint_positions: list[float] | None
    speed_mps: float | None
    limited: bool
    fault: str | None = None

    @classmethod
    def of(cls, r: RobotState) -> RobotOut:
        return cls(
            role=r.role,  # type: ignore[arg-type]
            map_id=r.map_id,
            target=PoseValue.of(r.target),
            actual=PoseValue.of(r.actual),
            joint_positions=None if r.joint_positions is None else list(r.joint_positions),
            speed_mps=r.speed_mps,
            limited=r.limited,
            fault=r.fault,
        )


class TeleopStateOut(BaseModel):
    engaged: bool
    estop: bool
    fault: str | None = Field(description="Null, or why the loop stopped.")
    loop: LoopOut | None = Field(description="Null when no control loop runs (--no-loop).")
    robots: dict[str, RobotOut]
    primary_target: PoseValue | None = None
    stamp_s: float
    seq: int

    @classmethod
    def of(cls, s: TeleopState) -> TeleopStateOut:
        return cls(
            engaged=s.engaged,
            estop=s.estop,
            fault=s.fault,
            loop=None if s.loop is None else LoopOut(**vars(s.loop)),
            robots={k: RobotOut.of(v) for k, v in s.robots.items()},
            primary_target=PoseValue.of(s.primary_target),
            stamp_s=s.stamp_s,
            seq=s.seq,
        )


def state_message(s: TeleopState) -> str:
    """The stream's state message: `{"type": "state", ...the teleop state}`, encoded by the
    model's own serializer in one pass (the stream sends one per reader at its rate)."""
    return '{"type":"state",' + TeleopStateOut.of(s).model_dump_json()[1:]


# health -------------------------------------------------------------------------------------
class Health(BaseModel):
    status: Literal["ok"]


class Ready(BaseModel):
    ready: bool
    store: bool
    loop: bool | None = Field(description="Loop running; null when no loop is configured.")
    schema_version: int | None = None
