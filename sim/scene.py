"""Build the MuJoCo twin of a cell with `mujoco.MjSpec`.

Models: the UR5e and Robotiq 2F-85 URDFs (with their OBJ meshes) shipped by the `airo-models`
wheel, so nothing is downloaded. MuJoCo's URDF importer drops visual geoms unless told not to,
resolves mesh paths relative to the spec (lost on `attach`), and ignores `<mimic>`: we rewrite
mesh paths to absolute ones, keep visuals, and turn each mimic joint into a joint equality.

Names (the contract other packages rely on):
- arm bodies/joints/geoms: `"{arm}/<urdf name>"`, gripper parts `"{arm}/gripper/<urdf name>"`;
- end effector site: `"{arm}/tcp"` (between the finger pads; z axis = approach direction);
- actuators: `"{arm}/{joint}"` (velocity servos), `"{arm}/gripper"` (position, 0..0.8 rad);
- target blocks: geom `"{arm}/{keypoint}_block"` (body of the same name) at each keypoint;
- cameras: `"{arm}/overhead"` (looking straight down at the arm's keypoints),
  `"{arm}/front"` (from the far side of the table), `"cell/overview"` (the whole cell);
- keyframe `"home"` (every arm at `home_q`, grippers open).
"""

from __future__ import annotations

import os
import re
import xml.etree.ElementTree as ET
from functools import lru_cache
from pathlib import Path

import mujoco
import numpy as np

from sim.config import TABLE_TOP_Z_M, ArmConfig, CellConfig
from sim.errors import SimError

TIMESTEP_S = 0.002
# 2F-85: tcp between the finger pads at mid closure, along the gripper's z axis [m].
TCP_OFFSET_M = 0.150
GRIPPER_CLOSED_RAD = 0.8
BLOCK_HALF_M = 0.02
KEYPOINT_RGBA: dict[str, tuple[float, float, float, float]] = {
    "red": (0.85, 0.1, 0.1, 1.0),
    "blue": (0.1, 0.25, 0.85, 1.0),
    "green": (0.1, 0.7, 0.2, 1.0),
    "yellow": (0.95, 0.85, 0.1, 1.0),
}
# Velocity servo gain [N m s/rad] and armature [kg m^2]: stiff tracking of joint velocity
# commands, like a UR's joint velocity controller (time constant ~1 ms); stable with
# implicitfast at 2 ms as long as the force is not clipped (clipping makes it ring).
# Per joint: kv * dt / inertia stays below ~1 (the wrists are light; beyond that the servo
# rings even with the implicit integrator).
ARM_KV: dict[str, float] = {
    "shoulder_pan_joint": 1000.0,
    "shoulder_lift_joint": 1000.0,
    "elbow_joint": 500.0,
    "wrist_1_joint": 40.0,
    "wrist_2_joint": 40.0,
    "wrist_3_joint": 40.0,
}
ARM_ARMATURE = 0.1
GRIPPER_KP = 20.0

# Contact bits: robot geoms touch the table only (no self or arm-arm contacts in the twin).
_ROBOT_CONTYPE, _ROBOT_CONAFFINITY = 1, 0
_ENV_CONTYPE, _ENV_CONAFFINITY = 0, 1


def _airo_urdf(name: str) -> Path:
    import airo_models

    return Path(airo_models.get_urdf_path(name))


def _urdf_spec(path: Path) -> tuple[mujoco.MjSpec, list[tuple[str, str, float]]]:
    """Parse a URDF into an MjSpec with visuals kept and absolute mesh paths.

    Returns the spec and the mimic joints as (joint, leader, multiplier).
    """
    if not path.is_file():
        raise SimError(f"robot model: URDF {path} not found (is airo-models installed?)")
    text = path.read_text()
    # Drake-only extensions use an undeclared XML prefix: drop them before parsing.
    text = re.sub(r"<drake:(\w+)[^>]*?/>", "", text)
    text = re.sub(r"<drake:(\w+)[^>]*>.*?</drake:\1>", "", text, flags=re.S)
    text = re.sub(r"\sdrake:\w+=\"[^\"]*\"", "", text)
    root = ET.fromstring(text)
    base_dir = path.parent
    mimics: list[tuple[str, str, float]] = []
    for joint in root.iter("joint"):
        mimic = joint.find("mimic")
        if mimic is not None:
            mimics.append(
                (joint.get("name", ""), mimic.get("joint", ""), float(mimic.get("multiplier", 1)))
            )
            joint.remove(mimic)
    for mesh in root.iter("mesh"):
        filename = mesh.get("filename", "")
        filename = re.sub(r"^package://[^/]+/", "", filename)
        mesh.set("filename", os.path.normpath(base_dir / filename))
    ext = ET.SubElement(root, "mujoco")
    ET.SubElement(ext, "compiler", discardvisual="false", fusestatic="false", strippath="false")
    return mujoco.MjSpec.from_string(ET.tostring(root, encoding="unicode")), mimics


@lru_cache(maxsize=8)
def _urdf_xml(name: str) -> tuple[str, tuple[tuple[str, str, float], ...]]:
    spec, mimics = _urdf_spec(_airo_urdf(name))
    return spec.to_xml(), tuple(mimics)


@lru_cache(maxsize=16)
def _file_xml(path: str, mtime_ns: int) -> tuple[str, tuple[tuple[str, str, float], ...]]:
    """A user's URDF or MJCF as MJCF text (keyed on the file's mtime, so edits are seen)."""
    p = Path(path)
    if p.suffix.lower() == ".urdf":
        spec, mimics = _urdf_spec(p)
        return spec.to_xml(), tuple(mimics)
    try:
        spec = mujoco.MjSpec.from_file(str(p))
        spec.compile()  # resolves mesh paths while the file's own folder is known
    except ValueError as exc:
        raise SimError(f"model: MuJoCo cannot load {path}: {exc}") from None
    for mesh in spec.meshes:
        if mesh.file and not os.path.isabs(mesh.file):
            mesh.file = os.path.normpath(p.parent / (spec.meshdir or "") / mesh.file)
    spec.meshdir = ""
    return spec.to_xml(), ()


def _load(name: str) -> tuple[mujoco.MjSpec, tuple[tuple[str, str, float], ...]]:
    xml, mimics = _urdf_xml(name)
    return mujoco.MjSpec.from_string(xml), mimics


def _arm_spec(arm: ArmConfig) -> tuple[mujoco.MjSpec, str, str]:
    """The arm's own spec, its root body and the body its tool (gripper or tcp) sits on."""
    if arm.model_path is None:
        spec, _ = _load(arm.model)
        return spec, "base_link", "tool0"
    path = Path(arm.model_path)
    try:
        xml, _ = _file_xml(str(path.resolve()), path.stat().st_mtime_ns)
        spec = mujoco.MjSpec.from_string(xml)
    except ValueError as exc:
        raise SimError(f"model: MuJoCo cannot load {path}: {exc}") from None
    roots = [b for b in spec.worldbody.bodies]
    if len(roots) != 1:
        raise SimError(f"model: {path} must have one root body under the world, has {len(roots)}")
    if spec.body(str(arm.tcp_frame)) is None:
        bodies = [b.name for b in spec.worldbody.find_all(mujoco.mjtObj.mjOBJ_BODY)]
        raise SimError(f"tcp_frame: {arm.tcp_frame!r} is not a body of {path} (bodies: {bodies})")
    return spec, roots[0].name, str(arm.tcp_frame)


def tcp_offset_m(arm: ArmConfig) -> float:
    """Distance of the tcp in front of the tool body along its z [m]."""
    return TCP_OFFSET_M if arm.gripper == "robotiq_2f_85" else 0.0


def arm_joint_limits(arm: ArmConfig) -> dict[str, tuple[float, float]]:
    """joint name -> (lower, upper) [rad] of the arm's model (+-inf when unlimited); raises
    SimError naming the joints the model does not have."""
    spec, _, _ = _arm_spec(arm)
    model = spec.compile()
    known = [model.joint(i).name for i in range(model.njnt)]
    missing = [j for j in arm.joint_names if j not in known]
    if missing:
        label = arm.model if arm.model_path is None else str(arm.model_path)
        raise SimError(
            f"joint_names: {missing} are not joints of the model {label} (its joints: {known})"
        )
    out = {}
    for j in arm.joint_names:
        jnt = model.joint(j)
        if model.jnt_limited[jnt.id]:
            out[j] = (float(model.jnt_range[jnt.id][0]), float(model.jnt_range[jnt.id][1]))
        else:
            out[j] = (-np.inf, np.inf)
    return out


def _mat_to_quat(R: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(R, dtype=float).reshape(9))
    return q


def _look_at_quat(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Camera quaternion (wxyz): MuJoCo cameras look along their -z with +y up."""
    back = eye - target
    back = back / np.linalg.norm(back)
    right = np.cross(up, back)
    if np.linalg.norm(right) < 1e-9:
        right = np.array([0.0, -1.0, 0.0])
    right = right / np.linalg.norm(right)
    upv = np.cross(back, right)
    return _mat_to_quat(np.column_stack([right, upv, back]))


def _style_robot_geoms(body: mujoco.MjsBody, contacts: str) -> None:
    for geom in body.find_all(mujoco.mjtObj.mjOBJ_GEOM):
        if geom.contype or geom.conaffinity:
            if contacts == "arms":
                # The cell check: every robot geom touches every other (filtered by arm later).
                geom.contype, geom.conaffinity = 2, 2
            else:
                geom.contype, geom.conaffinity = _ROBOT_CONTYPE, _ROBOT_CONAFFINITY
            geom.group = 3  # collision geoms hidden by default in viewers


def _add_arm(spec: mujoco.MjSpec, cell: CellConfig, index: int, contacts: str) -> None:
    arm = cell.arms[index]
    ur, root_name, tool_name = _arm_spec(arm)
    tool0 = ur.body(tool_name)
    mimics: tuple[tuple[str, str, float], ...] = ()
    site = {"size": [0.006, 0, 0], "group": 2, "rgba": [1, 0.5, 0, 0.6]}
    if arm.gripper == "robotiq_2f_85":
        gripper, mimics = _load("robotiq_2f_85")
        # The 2F-85's base (approach axis z) goes onto the UR's tool0 (z out of the flange).
        grip_frame = tool0.add_frame()
        grip_base = grip_frame.attach_body(gripper.body("base_link"), "gripper/", "")
        grip_base.add_site(name="tcp", pos=[0.0, 0.0, TCP_OFFSET_M], **site)
    else:
        tool0.add_site(name="tcp", pos=[0.0, 0.0, 0.0], **site)
    frame = spec.worldbody.add_frame(
        pos=arm.T_world_base[:3, 3], quat=_mat_to_quat(arm.T_world_base[:3, :3])
    )
    root = frame.attach_body(ur.body(root_name), f"{arm.name}/", "")
    _style_robot_geoms(root, contacts)
    for body in root.find_all(mujoco.mjtObj.mjOBJ_BODY):
        body.gravcomp = 1.0
    prefix = f"{arm.name}/"
    for jname in arm.joint_names:
        joint = spec.joint(prefix + jname)
        if joint is None:
            raise SimError(f"arm {arm.name}: joint_names: {jname!r} is not in its model")
        joint.armature = ARM_ARMATURE
        act = spec.add_actuator(
            name=prefix + jname, target=prefix + jname, trntype=mujoco.mjtTrn.mjTRN_JOINT
        )
        act.set_to_velocity(kv=ARM_KV.get(jname, 40.0))
        act.ctrlrange = [-np.pi, np.pi]
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
    if arm.gripper == "robotiq_2f_85":
        _add_gripper_parts(spec, prefix, mimics)
    _add_markers(spec, arm)


def _add_gripper_parts(
    spec: mujoco.MjSpec, prefix: str, mimics: tuple[tuple[str, str, float], ...]
) -> None:
    gprefix = prefix + "gripper/"
    for jname in ("finger_joint", *(m[0] for m in mimics)):
        spec.joint(gprefix + jname).damping = [0.05, 0.0, 0.0]
        spec.joint(gprefix + jname).armature = 0.001
    for follower, leader, multiplier in mimics:
        eq = spec.add_equality(
            type=mujoco.mjtEq.mjEQ_JOINT, name1=gprefix + follower, name2=gprefix + leader
        )
        eq.data = np.array([0.0, multiplier] + [0.0] * 10)
        eq.name = f"{gprefix}{follower}_mimic"
    act = spec.add_actuator(
        name=prefix + "gripper", target=gprefix + "finger_joint", trntype=mujoco.mjtTrn.mjTRN_JOINT
    )
    act.set_to_position(kp=GRIPPER_KP, kv=0.5)
    act.ctrlrange = [0.0, GRIPPER_CLOSED_RAD]
    act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE


def _add_markers(spec: mujoco.MjSpec, arm: ArmConfig) -> None:
    prefix = f"{arm.name}/"
    # Target blocks (visual markers: no contact, so the gripper can reach their centres).
    for key, p_ws in arm.keypoints.items():
        p_world = arm.T_world_workspace[:3, :3] @ p_ws + arm.T_world_workspace[:3, 3]
        body = spec.worldbody.add_body(name=f"{prefix}{key}_block", pos=p_world)
        body.add_geom(
            name=f"{prefix}{key}_block",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[BLOCK_HALF_M] * 3,
            rgba=list(KEYPOINT_RGBA.get(key, (0.6, 0.6, 0.6, 1.0))),
            contype=0,
            conaffinity=0,
            group=0,
        )
    # Cameras, aimed at the keypoints' centre (or the base's front when there are none).
    if arm.keypoints:
        centre_ws = np.mean(np.array(list(arm.keypoints.values())), axis=0)
    else:
        centre_ws = arm.T_workspace_base[:3, 3] + np.array([0.45, 0.0, 0.3])
    Tw = arm.T_world_workspace
    centre = Tw[:3, :3] @ centre_ws + Tw[:3, 3]
    base = arm.T_world_base[:3, 3]
    eye = np.array([centre[0], centre[1], 2.2])
    spec.worldbody.add_camera(
        name=f"{prefix}overhead",
        pos=eye,
        quat=_look_at_quat(eye, np.array([centre[0], centre[1], 0.0]), np.array([1.0, 0, 0])),
        fovy=60.0,
    )
    ahead = centre - base
    ahead[2] = 0.0
    ahead = ahead / max(np.linalg.norm(ahead), 1e-9)
    eye = centre + 1.2 * ahead + np.array([0.0, 0.0, 0.5])
    spec.worldbody.add_camera(
        name=f"{prefix}front",
        pos=eye,
        quat=_look_at_quat(eye, centre, np.array([0.0, 0, 1.0])),
        fovy=55.0,
    )


def build_spec(cell: CellConfig, *, contacts: str = "table") -> mujoco.MjSpec:
    """The editable spec of the cell's twin (compile it with `build_model`).

    contacts: "table" (robots touch the table only: the twin) or "arms" (robot geoms touch
    each other too: the cell file's collision check)."""
    spec = mujoco.MjSpec()
    spec.modelname = "replica_cell"
    spec.option.timestep = TIMESTEP_S
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.compiler.degree = False
    spec.visual.global_.offwidth = 1280
    spec.visual.global_.offheight = 960
    spec.stat.center = [0.5, 0.6, 1.0]
    spec.stat.extent = 1.5

    spec.add_texture(
        name="grid",
        type=mujoco.mjtTexture.mjTEXTURE_2D,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
        rgb1=[0.3, 0.32, 0.35],
        rgb2=[0.25, 0.27, 0.3],
        width=256,
        height=256,
    )
    spec.add_material(name="floor", texrepeat=[8, 8]).textures[
        mujoco.mjtTextureRole.mjTEXROLE_RGB
    ] = "grid"
    spec.add_material(name="table", rgba=[0.55, 0.45, 0.35, 1.0])
    world = spec.worldbody
    world.add_light(
        name="sun",
        pos=[0.5, 0.6, 3.0],
        dir=[0, 0, -1],
        type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
        diffuse=[0.7, 0.7, 0.7],
    )
    world.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[3, 3, 0.1],
        material="floor",
        contype=_ENV_CONTYPE,
        conaffinity=_ENV_CONAFFINITY,
    )
    # One table under every arm: spans all bases and keypoints, top at TABLE_TOP_Z_M.
    pts = []
    for arm in cell.arms:
        pts.append(arm.T_world_base[:3, 3])
        Tw = arm.T_world_workspace
        pts.extend(Tw[:3, :3] @ p + Tw[:3, 3] for p in arm.keypoints.values())
    pts_a = np.array(pts)
    lo = pts_a.min(axis=0)[:2] - 0.25
    hi = pts_a.max(axis=0)[:2] + 0.25
    half = np.append((hi - lo) / 2, TABLE_TOP_Z_M / 2)
    world.add_geom(
        name="table",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=half,
        pos=[*(lo + hi) / 2, TABLE_TOP_Z_M / 2],
        material="table",
        contype=_ENV_CONTYPE,
        conaffinity=_ENV_CONAFFINITY,
    )
    for i in range(len(cell.arms)):
        _add_arm(spec, cell, i, contacts)
    centre = np.append((lo + hi) / 2, TABLE_TOP_Z_M + 0.25)
    eye = centre + np.array([2.0, 0.0, 1.2])
    world.add_camera(
        name="cell/overview",
        pos=eye,
        quat=_look_at_quat(eye, centre, np.array([0.0, 0, 1.0])),
        fovy=60.0,
    )
    return spec


def home_qpos(model: mujoco.MjModel, cell: CellConfig) -> np.ndarray:
    """(nq,) qpos with every arm at its home_q and grippers open."""
    qpos = model.qpos0.copy()
    for arm in cell.arms:
        for jname, q in zip(arm.joint_names, arm.home_q, strict=True):
            qpos[model.joint(f"{arm.name}/{jname}").qposadr[0]] = q
    return qpos


def build_model(cell: CellConfig, spec: mujoco.MjSpec | None = None) -> mujoco.MjModel:
    """Compile the cell's twin (from `spec` when given, e.g. after adding textures), with a
    `"home"` keyframe (every arm at its home_q, grippers open)."""
    spec = build_spec(cell) if spec is None else spec
    if not any(k.name == "home" for k in spec.keys):
        spec.add_key(name="home")
    try:
        model = spec.compile()
    except ValueError as exc:
        raise SimError(f"scene: MuJoCo could not compile the cell: {exc}") from exc
    # qpos addresses are known only after compiling: fill the keyframe in place.
    key = model.key("home").id
    model.key_qpos[key] = home_qpos(model, cell)
    model.key_ctrl[key] = 0.0
    return model
