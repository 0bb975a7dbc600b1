"""MuJoCo twin, robot backends and the control loop."""

from sim.backend import JointState, RobotBackend
from sim.config import ArmConfig, CellConfig, paper_cell
from sim.errors import AdmissionError, BackendError, SimError, TargetError
from sim.loop import ControlLoop
from sim.loop_config import LoopConfig
from sim.mujoco_backend import MujocoBackend
from sim.scene import build_model, build_spec
from sim.snapshot import LoopSnapshot, RobotSnapshot

__all__ = [
    "AdmissionError",
    "ArmConfig",
    "BackendError",
    "CellConfig",
    "ControlLoop",
    "JointState",
    "LoopConfig",
    "LoopSnapshot",
    "MujocoBackend",
    "RobotBackend",
    "RobotSnapshot",
    "SimError",
    "TargetError",
    "build_model",
    "build_spec",
    "paper_cell",
]
