"""MuJoCo twin, robot backends and the control loop."""

from sim.backend import JointState, RobotBackend
from sim.errors import BackendError, SimError

__all__ = ["BackendError", "JointState", "RobotBackend", "SimError"]
