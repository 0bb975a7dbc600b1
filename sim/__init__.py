"""MuJoCo twin, robot backends and the control loop.

Names are imported on first use (PEP 562), so `import sim` (or `import sim.capture`) loads
neither MuJoCo, mink nor Zenoh until a name that needs them is asked for.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from sim.backend import JointState, RobotBackend
from sim.errors import AdmissionError, BackendError, SimError, TargetError

if TYPE_CHECKING:
    from sim.cell_file import CellFileError
    from sim.config import ArmConfig, Box, CellConfig, load_cell, paper_cell
    from sim.loop import ControlLoop
    from sim.loop_config import LoopConfig
    from sim.mujoco_backend import MujocoBackend
    from sim.robot_sim import RobotSim, RobotSimConfig
    from sim.scene import build_model, build_spec
    from sim.snapshot import LoopSnapshot, RobotSnapshot
    from sim.zenoh_backend import ZenohBackend, ZenohConfig

_LAZY: dict[str, str] = {
    "ArmConfig": "sim.config",
    "CellConfig": "sim.config",
    "paper_cell": "sim.config",
    "load_cell": "sim.config",
    "Box": "sim.config",
    "CellFileError": "sim.cell_file",
    "ControlLoop": "sim.loop",
    "LoopConfig": "sim.loop_config",
    "MujocoBackend": "sim.mujoco_backend",
    "RobotSim": "sim.robot_sim",
    "RobotSimConfig": "sim.robot_sim",
    "build_model": "sim.scene",
    "build_spec": "sim.scene",
    "LoopSnapshot": "sim.snapshot",
    "RobotSnapshot": "sim.snapshot",
    "ZenohBackend": "sim.zenoh_backend",
    "ZenohConfig": "sim.zenoh_backend",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'sim' has no attribute '{name}'")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


__all__ = [
    "AdmissionError",
    "ArmConfig",
    "BackendError",
    "Box",
    "CellConfig",
    "CellFileError",
    "ControlLoop",
    "JointState",
    "LoopConfig",
    "LoopSnapshot",
    "MujocoBackend",
    "RobotBackend",
    "RobotSim",
    "RobotSimConfig",
    "RobotSnapshot",
    "SimError",
    "TargetError",
    "ZenohBackend",
    "ZenohConfig",
    "build_model",
    "build_spec",
    "load_cell",
    "paper_cell",
]
