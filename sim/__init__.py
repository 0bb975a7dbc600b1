"""MuJoCo twin, robot backends and the control loop."""

from sim.backend import JointState, RobotBackend
from sim.config import ArmConfig, CellConfig, paper_cell
from sim.errors import AdmissionError, BackendError, SimError, TargetError
from sim.loop import ControlLoop
from sim.loop_config import LoopConfig
from sim.mujoco_backend import MujocoBackend
from sim.robot_sim import RobotSim, RobotSimConfig
from sim.scene import build_model, build_spec
from sim.snapshot import LoopSnapshot, RobotSnapshot
from sim.zenoh_backend import ZenohBackend, ZenohConfig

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
    "RobotSim",
    "RobotSimConfig",
    "RobotSnapshot",
    "SimError",
    "TargetError",
    "ZenohBackend",
    "ZenohConfig",
    "build_model",
    "build_spec",
    "paper_cell",
]
