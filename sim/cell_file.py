"""The cell file (TOML): which arms stand where, what they are, what they are called.

    name = "paper"
    [[arms]]
    name = "left_arm"
    role = "primary"                      # primary | follower (exactly one primary)
    model = "ur5e"                        # ur5e | ur3e | path to a .urdf / MJCF .xml
    gripper = "robotiq_2f_85"             # robotiq_2f_85 | none
    base = { position = [0.05, 0.3, 0.86], wxyz = [1, 0, 0, 0] }
    workspace = { position = [0, 0, 0] }  # pose of its workspace frame in the world
    home_q = [-0.245, -1.466, 1.583, -1.687, -1.571, -1.816]
    namespace = "left_arm"                # Zenoh / ROS namespace (default: the name)
    box = { lo = [0.2, -0.2, 0.85], hi = [1.0, 0.8, 1.45] }
    keypoints = { red = [0.79, 0.48, 1.02] }

Only `name`, `role` and `model` are required (see docs/cell.md). `parse_cell` turns the text
into a `CellConfig` (pure: the types' own checks); `check_cell` then asks MuJoCo what only the
models know (joint names, joint limits, collisions at home, reach of the box). `load_cell`
does both; every error names the arm and the field.
"""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from sim.config import (
    BASE_IN_WORKSPACE_M,
    BUILTIN_MODELS,
    HOME_Q,
    UR_JOINTS,
    ArmConfig,
    Box,
    CellConfig,
    translation,
)
from sim.errors import SimError

ARM_KEYS = (
    "name",
    "role",
    "model",
    "joint_names",
    "tcp_frame",
    "gripper",
    "base",
    "workspace",
    "home_q",
    "namespace",
    "box",
    "keypoints",
)
# Elbow up, gripper down over (0.35, 0.3, 1.1) in the standard workspace (found with the IK):
# the UR3e's reach (0.5 m) does not get to the UR5e's home target.
UR3E_HOME_Q = (-0.4521, -1.6126, 1.1927, -1.1509, -1.5708, -2.0229)
DEFAULT_HOME_Q: dict[str, tuple[float, ...]] = {"ur5e": HOME_Q, "ur3e": UR3E_HOME_Q}


class CellFileError(SimError):
    """A cell file that cannot be used: names the file, the arm and the field."""


def paper_cell_path() -> Path:
    """The shipped paper cell (`sim/cells/paper.toml`)."""
    return Path(str(resources.files("sim").joinpath("cells/paper.toml")))


def _where(source: str, index: int | None, name: Any) -> str:
    if index is None:
        return f"cell file {source}"
    label = f" ({name})" if isinstance(name, str) and name else ""
    return f"cell file {source}: arms[{index}]{label}"


def _vector(value: Any, n: int, field: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise CellFileError(f"{field}: must be {n} numbers, got {value!r}") from None
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise CellFileError(f"{field}: must be {n} finite numbers, got {value!r}")
    return a


def parse_pose(value: Any, field: str) -> np.ndarray:
    """`{ position = [x, y, z], wxyz = [w, x, y, z] }` (or `rotation` = a 3x3 matrix, rows)
    -> (4, 4). Missing parts are the identity."""
    if not isinstance(value, dict):
        raise CellFileError(f"{field}: must be a table {{ position = [...], wxyz = [...] }}")
    unknown = sorted(set(value) - {"position", "wxyz", "rotation"})
    if unknown:
        raise CellFileError(
            f"{field}: unknown key {unknown[0]!r} (known: position, wxyz, rotation)"
        )
    T = np.eye(4)
    T[:3, 3] = _vector(value.get("position", [0.0, 0.0, 0.0]), 3, f"{field}.position")
    if "wxyz" in value and "rotation" in value:
        raise CellFileError(f"{field}: give wxyz or rotation, not both")
    if "wxyz" in value:
        q = _vector(value["wxyz"], 4, f"{field}.wxyz")
        n = float(np.linalg.norm(q))
        if abs(n - 1.0) > 1e-3:
            raise CellFileError(
                f"{field}.wxyz: {q.tolist()} is not a proper rotation (a unit quaternion; "
                f"its norm is {n:.6g})"
            )
        w, x, y, z = q / n
        T[:3, :3] = [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    elif "rotation" in value:
        try:
            R = np.asarray(value["rotation"], dtype=float)
        except (TypeError, ValueError):
            raise CellFileError(f"{field}.rotation: must be a 3x3 matrix of numbers") from None
        if R.shape != (3, 3) or not np.all(np.isfinite(R)):
            raise CellFileError(f"{field}.rotation: must be a finite 3x3 matrix (3 rows)")
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) <= 0:
            raise CellFileError(
                f"{field}.rotation: not a proper rotation (orthonormal with det +1; "
                f"det = {np.linalg.det(R):.4g})"
            )
        u, _, vt = np.linalg.svd(R)
        T[:3, :3] = u @ vt
    return T


def _box(value: Any, field: str) -> Box:
    if not isinstance(value, dict) or set(value) != {"lo", "hi"}:
        raise CellFileError(f"{field}: must be a table {{ lo = [x, y, z], hi = [x, y, z] }}")
    lo = _vector(value["lo"], 3, f"{field}.lo")
    hi = _vector(value["hi"], 3, f"{field}.hi")
    try:
        return Box(tuple(lo), tuple(hi))
    except SimError as exc:
        raise CellFileError(f"{field}: {str(exc).removeprefix('box: ')}") from None


def _arm(raw: Any, index: int, source: str, base_dir: Path) -> ArmConfig:
    where = _where(source, index, raw.get("name") if isinstance(raw, dict) else None)
    if not isinstance(raw, dict):
        raise CellFileError(f"{where}: each [[arms]] entry must be a table")
    unknown = sorted(set(raw) - set(ARM_KEYS))
    if unknown:
        raise CellFileError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(ARM_KEYS)})")
    for key in ("name", "role", "model"):
        if key not in raw:
            raise CellFileError(f"{where}: {key} is missing (name, role and model are required)")
        if not isinstance(raw[key], str):
            raise CellFileError(f"{where}.{key}: must be a string, got {raw[key]!r}")
    try:
        model = raw["model"]
        model_path = None
        if model not in BUILTIN_MODELS:
            if not model.lower().endswith((".urdf", ".xml")):
                raise CellFileError(
                    f"model: {model!r} is unknown (known: {', '.join(BUILTIN_MODELS)}, or a "
                    ".urdf / MJCF .xml file)"
                )
            model_path = Path(model) if Path(model).is_absolute() else base_dir / model
            if not model_path.is_file():
                raise CellFileError(f"model: file {str(model_path)!r} not found")
            if "joint_names" not in raw or "home_q" not in raw:
                raise CellFileError("model: a model file needs joint_names and home_q")
        T_world_ws = parse_pose(raw.get("workspace", {}), "workspace")
        if "base" in raw:
            T_world_base = parse_pose(raw["base"], "base")
        else:
            T_world_base = T_world_ws @ translation(BASE_IN_WORKSPACE_M)
        joint_names = raw.get("joint_names", UR_JOINTS)
        if not isinstance(joint_names, list | tuple) or not all(
            isinstance(j, str) for j in joint_names
        ):
            raise CellFileError(f"joint_names: must be a list of strings, got {joint_names!r}")
        home = raw.get("home_q", DEFAULT_HOME_Q.get(model))
        home_q = _vector(home, len(joint_names), "home_q")
        kps = raw.get("keypoints", {})
        if not isinstance(kps, dict):
            raise CellFileError("keypoints: must be a table name = [x, y, z]")
        keypoints = {str(k): _vector(v, 3, f"keypoints.{k}") for k, v in kps.items()}
        for key in ("namespace", "gripper", "tcp_frame"):
            if key in raw and not isinstance(raw[key], str):
                raise CellFileError(f"{key}: must be a string, got {raw[key]!r}")
        return ArmConfig(
            name=raw["name"],
            role=raw["role"],  # type: ignore[arg-type]
            T_world_base=T_world_base,
            T_world_workspace=T_world_ws,
            keypoints=keypoints,
            joint_names=tuple(joint_names),
            home_q=home_q,
            model=model if model_path is None else model_path.stem,
            model_path=model_path,
            tcp_frame=raw.get("tcp_frame"),
            gripper=raw.get("gripper", "robotiq_2f_85"),
            namespace=raw.get("namespace"),
            box=_box(raw["box"], "box") if "box" in raw else None,
        )
    except CellFileError as exc:
        raise CellFileError(f"{where}.{exc}") from None
    except SimError as exc:
        # The types' own messages start with "arm NAME: "; the file location replaces it.
        text = str(exc)
        prefix = f"arm {raw['name']}: "
        raise CellFileError(f"{where}: {text.removeprefix(prefix)}") from None


def parse_cell(text: str, source: str = "<text>", base_dir: Path | None = None) -> CellConfig:
    """The cell of a TOML text (the types' checks only; `check_cell` does the models')."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CellFileError(f"cell file {source}: not valid TOML ({exc})") from None
    return cell_from_table(doc, source, base_dir)


def cell_from_table(doc: Any, source: str = "[cell]", base_dir: Path | None = None) -> CellConfig:
    """The cell of a parsed TOML table (e.g. the `[cell]` table of a settings file)."""
    if not isinstance(doc, dict):
        raise CellFileError(f"cell file {source}: must be a table with name and [[arms]]")
    unknown = sorted(set(doc) - {"name", "arms"})
    if unknown:
        raise CellFileError(f"cell file {source}: unknown key {unknown[0]!r} (known: name, arms)")
    if not isinstance(doc.get("name"), str):
        raise CellFileError(f'cell file {source}: name is missing (a top-level name = "...")')
    raw_arms = doc.get("arms")
    if not isinstance(raw_arms, list) or not raw_arms:
        raise CellFileError(f"cell file {source}: no [[arms]] tables")
    base = Path(".") if base_dir is None else base_dir
    arms = [_arm(raw, i, source, base) for i, raw in enumerate(raw_arms)]
    try:
        return CellConfig(arms=tuple(arms), name=doc["name"])
    except SimError as exc:
        raise CellFileError(f"cell file {source}: {exc}") from None


def read_cell(path: str | Path | None) -> CellConfig:
    """Parse a cell file (None: the shipped paper cell) without the model checks."""
    p = paper_cell_path() if path is None else Path(path)
    if not p.is_file():
        raise CellFileError(f"cell: file {str(p)!r} does not exist")
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise CellFileError(f"cell: cannot read {str(p)!r}: {exc}") from None
    return parse_cell(text, source=str(p), base_dir=p.resolve().parent)


_CHECKED: dict[tuple[str, int], CellConfig] = {}


def load_cell(path: str | Path | None = None, *, check: bool = True) -> CellConfig:
    """The cell of a TOML file (None: the shipped paper cell), checked against its models in
    MuJoCo when `check` (joint names and limits, collisions at home, reach of each box).
    Raises CellFileError naming the file, the arm and the field. A checked file is kept
    (by path and modification time), so loading it again is free."""
    p = paper_cell_path() if path is None else Path(path)
    if not check:
        return read_cell(p)
    try:
        key = (str(p.resolve()), p.stat().st_mtime_ns)
    except OSError:
        return read_cell(p)  # raises the "does not exist" error
    cell = _CHECKED.get(key)
    if cell is None:
        cell = read_cell(p)
        check_cell(cell, source=str(p))
        _CHECKED[key] = cell
    return cell


def check_cell(cell: CellConfig, source: str = "<cell>") -> None:
    """What only the models know; raises CellFileError. Builds MuJoCo specs (~0.1 s/arm)."""
    import mujoco

    from sim.scene import arm_joint_limits, build_spec, tcp_offset_m

    for i, arm in enumerate(cell.arms):
        where = _where(source, i, arm.name)
        try:
            limits = arm_joint_limits(arm)
        except SimError as exc:
            raise CellFileError(f"{where}: {exc}") from None
        for jname, q in zip(arm.joint_names, arm.home_q, strict=True):
            lo, hi = limits[jname]
            if not lo - 1e-9 <= q <= hi + 1e-9:
                raise CellFileError(
                    f"{where}.home_q: {jname} = {q:g} rad is outside its joint limits "
                    f"[{lo:g}, {hi:g}] rad"
                )
    # Collisions at home: every arm's collision geoms against every other arm's.
    spec = build_spec(cell, contacts="arms")
    try:
        model = spec.compile()
    except ValueError as exc:
        raise CellFileError(
            f"cell file {source}: MuJoCo could not compile the cell: {exc}"
        ) from None
    data = mujoco.MjData(model)
    from sim.scene import home_qpos

    data.qpos[:] = home_qpos(model, cell)
    mujoco.mj_forward(model, data)
    index = {a.name: i for i, a in enumerate(cell.arms)}
    for c in data.contact[: data.ncon]:
        a = _arm_of_geom(model, c.geom1)
        b = _arm_of_geom(model, c.geom2)
        if a is not None and b is not None and a != b and c.dist < -1e-3:
            first, second = sorted((a, b), key=index.__getitem__)
            g1 = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, model.geom_bodyid[c.geom1])
            g2 = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, model.geom_bodyid[c.geom2])
            raise CellFileError(
                f"{_where(source, index[second], second)}.base: at home its links collide with "
                f"arm {first} ({g1} touches {g2}, {-c.dist * 1e3:.0f} mm deep)"
            )
    # Reach: some point of the box must be a pose the arm can take, gripper pointing down.
    for i, arm in enumerate(cell.arms):
        if arm.box is None or arm.reach_m is None:
            continue
        T_ws_base = arm.T_workspace_base
        shoulder = T_ws_base[:3, :3] @ np.array([0, 0, arm.shoulder_m]) + T_ws_base[:3, 3]
        down_ws = arm.T_world_workspace[:3, :3].T @ np.array([0.0, 0.0, -1.0])
        centre = shoulder + tcp_offset_m(arm) * down_ws  # where a tcp below the flange may be
        lo, hi = np.array(arm.box.lo_m), np.array(arm.box.hi_m)
        nearest = np.clip(centre, lo, hi)
        d = float(np.linalg.norm(nearest - centre))
        if d > arm.reach_m:
            corners = arm.box.corners()
            far = [
                f"{np.round(c, 3).tolist()} ({np.linalg.norm(c - centre):.2f} m)" for c in corners
            ]
            raise CellFileError(
                f"{_where(source, i, arm.name)}.box: the {arm.model} cannot reach any of it "
                f"(reach {arm.reach_m} m from the shoulder; nearest point {d:.2f} m away); "
                f"corners out of reach: {', '.join(far)}"
            )


def _arm_of_geom(model: Any, geom: int) -> str | None:
    import mujoco

    name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, model.geom_bodyid[geom]) or ""
    return name.split("/", 1)[0] if "/" in name else None
