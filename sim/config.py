"""The cell: which arms stand where, their workspace frames, keypoints and home poses.

Frames (see docs/control.md): `world` has z up with the floor at z = 0. Each arm has a
*workspace frame*; its keypoints, its targets and everything the loop reports about it are
expressed there. For the paper's cell the left arm's workspace frame is the world frame and the
right arm's is the world frame shifted by +0.6 m in y, so the paper's Experiment 1/2 numbers are
workspace coordinates as printed (z 0.9-1.26 m: the table top is at z = 0.86 m).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Literal

import numpy as np

from sim.errors import SimError

UR_JOINTS: tuple[str, ...] = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)

KEYPOINT_NAMES: tuple[str, ...] = ("red", "blue", "green", "yellow")

# The paper's Table "Target positions in each environment", Experiment 1 (preset) [m].
EXP1_LEFT: dict[str, tuple[float, float, float]] = {
    "red": (0.79, 0.48, 1.02),
    "blue": (0.55, 0.16, 1.22),
    "green": (0.45, 0.41, 1.26),
    "yellow": (0.68, 0.24, 1.02),
}
EXP1_RIGHT: dict[str, tuple[float, float, float]] = {
    "red": (0.50, 0.20, 1.20),
    "blue": (0.70, 0.20, 1.20),
    "green": (0.70, 0.40, 1.20),
    "yellow": (0.50, 0.40, 1.20),
}
# Experiment 2 (detected with AprilTags in the paper) [m].
EXP2_LEFT: dict[str, tuple[float, float, float]] = {
    "red": (0.746, 0.344, 1.061),
    "blue": (0.482, 0.334, 0.912),
    "green": (0.849, 0.146, 0.961),
    "yellow": (0.564, 0.059, 0.896),
}
EXP2_RIGHT: dict[str, tuple[float, float, float]] = {
    "red": (0.492, 0.502, 0.898),
    "blue": (0.488, 0.163, 0.919),
    "green": (0.721, 0.164, 0.927),
    "yellow": (0.756, 0.506, 0.905),
}

TABLE_TOP_Z_M = 0.86
MAX_FOLLOWERS = 15
# Arm base in its workspace frame: on the table, behind the keypoints, facing +x.
BASE_IN_WORKSPACE_M = (0.05, 0.30, TABLE_TOP_Z_M)
# Elbow up, gripper pointing down at (0.6, 0.3, 1.15) in the workspace frame, the centre of
# the paper's keypoints (found with the IK, see docs/control.md).
HOME_Q = (-0.245, -1.466, 1.583, -1.687, -1.571, -1.816)
HOME_TCP_M = (0.6, 0.3, 1.15)
# The paper's cell: the right arm stands +0.6 m in y from the left arm.
RIGHT_ARM_OFFSET_M = (0.0, 0.6, 0.0)

# Gripper pointing straight down (tcp z axis = -world z), wxyz.
DOWN_WXYZ = (0.0, 1.0, 0.0, 0.0)

# The workspace box of an arm that names none, in its workspace frame [m] (written once here:
# the settings, the loop and the services take it from this line).
DEFAULT_BOX_LO_M: tuple[float, float, float] = (0.2, -0.2, 0.85)
DEFAULT_BOX_HI_M: tuple[float, float, float] = (1.0, 0.8, 1.45)

# Arm models the twin ships (airo-models URDFs): reach from the shoulder to the flange [m] and
# the height of the shoulder above the base [m].
BUILTIN_MODELS: dict[str, dict[str, float]] = {
    "ur5e": {"reach_m": 0.85, "shoulder_m": 0.1625},
    "ur3e": {"reach_m": 0.50, "shoulder_m": 0.15185},
}
GRIPPERS: tuple[str, ...] = ("robotiq_2f_85", "none")


def translation(xyz: tuple[float, float, float] | np.ndarray) -> np.ndarray:
    """A (4, 4) homogeneous transform that only translates by xyz [m]."""
    T = np.eye(4)
    T[:3, 3] = np.asarray(xyz, dtype=float)
    return T


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class Box:
    """An axis-aligned box in an arm's workspace frame: lo_m < hi_m on every axis [m]."""

    lo_m: tuple[float, float, float] = DEFAULT_BOX_LO_M
    hi_m: tuple[float, float, float] = DEFAULT_BOX_HI_M

    def __post_init__(self) -> None:
        for label in ("lo_m", "hi_m"):
            v = tuple(float(x) for x in np.asarray(getattr(self, label), dtype=float).ravel())
            if len(v) != 3 or not all(np.isfinite(v)):
                raise SimError(f"box.{label[:2]}: must be 3 finite numbers [m], got {v}")
            object.__setattr__(self, label, v)
        if any(lo >= hi for lo, hi in zip(self.lo_m, self.hi_m, strict=True)):
            raise SimError(
                f"box: lo must be below hi on every axis, got lo {list(self.lo_m)} "
                f"and hi {list(self.hi_m)}"
            )

    def corners(self) -> np.ndarray:
        """(8, 3) corners, x fastest."""
        lo, hi = self.lo_m, self.hi_m
        return np.array(
            [[(lo, hi)[i & 1][0], (lo, hi)[(i >> 1) & 1][1], (lo, hi)[i >> 2][2]] for i in range(8)]
        )


@dataclass(frozen=True)
class ArmConfig:
    """One arm of the cell: the one place its facts live.

    T_world_base: (4, 4) pose of the arm's base (UR `base_link`) in the world.
    T_world_workspace: (4, 4) pose of the arm's workspace frame in the world.
    keypoints: name -> (3,) keypoint position in the workspace frame [m].
    joint_names: the arm's joints in command order (without the "{name}/" prefix).
    home_q: (n,) home joint positions [rad].
    model: "ur5e" or "ur3e" (shipped), or a URDF / MJCF file (`model_path`).
    tcp_frame: the body of a user model the gripper (or, without one, the tcp) sits on;
        None for the shipped models (their `tool0`).
    gripper: "robotiq_2f_85" or "none".
    namespace: Zenoh / ROS namespace of the arm's driver (default: the arm's name).
    box: its workspace box (workspace frame); None takes the settings' default box.
    """

    name: str
    role: Literal["primary", "follower"]
    T_world_base: np.ndarray
    T_world_workspace: np.ndarray
    keypoints: Mapping[str, np.ndarray] = field(default_factory=dict)
    joint_names: tuple[str, ...] = UR_JOINTS
    home_q: np.ndarray = field(default_factory=lambda: np.array(HOME_Q))
    model: str = "ur5e"
    model_path: Path | None = None
    tcp_frame: str | None = None
    gripper: str = "robotiq_2f_85"
    namespace: str | None = None
    box: Box | None = None

    def __post_init__(self) -> None:
        if not self.name or "/" in self.name or not self.name.isidentifier():
            raise SimError(f"arm name: {self.name!r} must be a non-empty identifier without '/'")
        if self.role not in ("primary", "follower"):
            raise SimError(
                f"arm {self.name}: role must be 'primary' or 'follower', not {self.role!r}"
            )
        if self.model_path is None and self.model not in BUILTIN_MODELS:
            raise SimError(
                f"arm {self.name}: model {self.model!r} is unknown (known: "
                f"{', '.join(BUILTIN_MODELS)}, or a .urdf / .xml file)"
            )
        if self.model_path is not None:
            path = Path(self.model_path)
            if not path.is_file():
                raise SimError(f"arm {self.name}: model file {str(path)!r} not found")
            if path.suffix.lower() not in (".urdf", ".xml"):
                raise SimError(
                    f"arm {self.name}: model file {str(path)!r} must be a .urdf or an MJCF .xml"
                )
            if not self.tcp_frame:
                raise SimError(f"arm {self.name}: tcp_frame is needed with a model file")
            object.__setattr__(self, "model_path", path)
        if self.gripper not in GRIPPERS:
            raise SimError(
                f"arm {self.name}: gripper {self.gripper!r} is unknown (known: "
                f"{', '.join(GRIPPERS)})"
            )
        ns = self.name if self.namespace is None else str(self.namespace)
        if not ns or any(c in ns for c in "*?$# ") or ns.startswith("/") or ns.endswith("/"):
            raise SimError(
                f"arm {self.name}: namespace {ns!r} must be a non-empty key path without "
                "wildcards or leading/trailing '/'"
            )
        object.__setattr__(self, "namespace", ns)
        if self.box is not None and not isinstance(self.box, Box):
            raise SimError(f"arm {self.name}: box must be a Box")
        for label in ("T_world_base", "T_world_workspace"):
            T = np.asarray(getattr(self, label), dtype=float)
            if T.shape != (4, 4) or not np.all(np.isfinite(T)):
                raise SimError(f"arm {self.name}: {label} must be a finite (4, 4) transform")
            R = T[:3, :3]
            if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
                raise SimError(f"arm {self.name}: {label} rotation is not a proper rotation")
            object.__setattr__(self, label, _frozen(T))
        kps: dict[str, np.ndarray] = {}
        for key, value in dict(self.keypoints).items():
            p = np.asarray(value, dtype=float)
            if p.shape != (3,) or not np.all(np.isfinite(p)):
                raise SimError(f"arm {self.name}: keypoint {key!r} must be a finite (3,) position")
            if not str(key).isidentifier():
                raise SimError(f"arm {self.name}: keypoint name {key!r} must be an identifier")
            kps[str(key)] = _frozen(p)
        object.__setattr__(self, "keypoints", MappingProxyType(kps))
        names = tuple(str(j) for j in self.joint_names)
        if not names or len(set(names)) != len(names) or not all(names):
            raise SimError(f"arm {self.name}: joint_names must be distinct non-empty names")
        if len(names) != 6:
            # The loop, the backends and the Zenoh driver contract drive 6-joint arms.
            raise SimError(f"arm {self.name}: joint_names must name 6 arm joints, got {len(names)}")
        object.__setattr__(self, "joint_names", names)
        q = np.asarray(self.home_q, dtype=float)
        if q.shape != (len(names),) or not np.all(np.isfinite(q)):
            raise SimError(
                f"arm {self.name}: home_q must be {len(names)} finite joint positions [rad], "
                f"got shape {q.shape}"
            )
        object.__setattr__(self, "home_q", _frozen(q))

    @property
    def dof(self) -> int:
        return len(self.joint_names)

    @property
    def reach_m(self) -> float | None:
        """Shoulder-to-flange reach of a shipped model [m] (None for a user model)."""
        facts = BUILTIN_MODELS.get(self.model) if self.model_path is None else None
        return None if facts is None else facts["reach_m"]

    @property
    def shoulder_m(self) -> float:
        """Height of the shoulder joint above the base [m] (0 for a user model)."""
        facts = BUILTIN_MODELS.get(self.model) if self.model_path is None else None
        return 0.0 if facts is None else facts["shoulder_m"]

    def box_or(self, lo_m: tuple[float, float, float], hi_m: tuple[float, float, float]) -> Box:
        """Its own box, else the given default."""
        return self.box if self.box is not None else Box(tuple(lo_m), tuple(hi_m))

    @property
    def T_workspace_base(self) -> np.ndarray:  # noqa: N802 - the T_a_b pose convention
        """(4, 4) pose of the base in the workspace frame."""
        return np.linalg.inv(self.T_world_workspace) @ self.T_world_base

    def keypoint_array(self, names: tuple[str, ...] | None = None) -> np.ndarray:
        """(K, 3) keypoints in `names` order (default: insertion order) [m]."""
        names = tuple(self.keypoints) if names is None else names
        return np.array([self.keypoints[n] for n in names], dtype=float).reshape(-1, 3)


@dataclass(frozen=True)
class CellConfig:
    """The arms of a cell: exactly one primary, 0 to MAX_FOLLOWERS followers."""

    arms: tuple[ArmConfig, ...]
    name: str = "cell"

    def __post_init__(self) -> None:
        arms = tuple(self.arms)
        object.__setattr__(self, "arms", arms)
        if not self.name or not str(self.name).replace("-", "_").isidentifier():
            raise SimError(f"cell name: {self.name!r} must be an identifier ('-' allowed)")
        if not arms:
            raise SimError("cell.arms: at least one arm is needed")
        names = [a.name for a in arms]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise SimError(f"cell.arms: arm name {dup[0]!r} is used twice (names must be unique)")
        primaries = [a.name for a in arms if a.role == "primary"]
        if len(primaries) != 1:
            raise SimError(
                "cell.arms: exactly one primary arm (role = 'primary') is needed, got "
                f"{len(primaries)}{' (' + ', '.join(primaries) + ')' if primaries else ''}"
            )
        if len(arms) - 1 > MAX_FOLLOWERS:
            raise SimError(f"cell.arms: at most {MAX_FOLLOWERS} followers, got {len(arms) - 1}")
        spaces = [a.namespace for a in arms]
        dup = sorted({n for n in spaces if spaces.count(n) > 1})
        if dup:
            raise SimError(f"cell.arms: namespace {dup[0]!r} is used by two arms")

    @property
    def primary(self) -> ArmConfig:
        return next(a for a in self.arms if a.role == "primary")

    @property
    def followers(self) -> tuple[ArmConfig, ...]:
        return tuple(a for a in self.arms if a.role == "follower")

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(a.name for a in self.arms)

    def arm(self, name: str) -> ArmConfig:
        for a in self.arms:
            if a.name == name:
                return a
        raise SimError(f"robot: unknown arm {name!r}; the cell has {list(self.names)}")


def arm_at(
    name: str,
    role: Literal["primary", "follower"],
    workspace_origin_m: tuple[float, float, float],
    keypoints: Mapping[str, tuple[float, float, float]] | None = None,
) -> ArmConfig:
    """An arm standing in the standard place of a workspace whose frame sits at
    `workspace_origin_m` in the world (frames parallel to the world)."""
    T_world_workspace = translation(workspace_origin_m)
    return ArmConfig(
        name=name,
        role=role,
        T_world_base=T_world_workspace @ translation(BASE_IN_WORKSPACE_M),
        T_world_workspace=T_world_workspace,
        keypoints={k: np.array(v) for k, v in (keypoints or {}).items()},
    )


def paper_cell(experiment: int = 1) -> CellConfig:
    """The paper's dual-arm cell: `left_arm` (primary) and `right_arm` (+0.6 m in y).

    experiment: 1 or 2, which table of keypoints to place (Left Arm column for `left_arm`,
    Right Arm column for `right_arm`).
    """
    if experiment not in (1, 2):
        raise SimError(f"experiment: must be 1 or 2, not {experiment!r}")
    from dataclasses import replace

    from sim.cell_file import read_cell

    cell = read_cell(None)  # sim/cells/paper.toml: Experiment 1's keypoints
    if experiment == 1:
        return cell
    kps = {"left_arm": EXP2_LEFT, "right_arm": EXP2_RIGHT}
    return replace(cell, arms=tuple(replace(a, keypoints=kps[a.name]) for a in cell.arms))


def load_cell(path: str | Path | None = None) -> CellConfig:
    """The cell of a TOML cell file (None: the shipped paper cell), checked against its models
    (see sim/cell_file.py); raises CellFileError naming the arm and the field."""
    from sim.cell_file import load_cell as load

    return load(path)
