"""Shared fixtures of the sim tests: the paper's cell and its compiled twin (built once)."""

from __future__ import annotations

import mujoco
import pytest

from sim import CellConfig, LoopConfig, MujocoBackend, build_model, paper_cell
from sim.ik import build_ik_model


@pytest.fixture(scope="session")
def cell() -> CellConfig:
    return paper_cell()


@pytest.fixture(scope="session")
def paper_model(cell: CellConfig) -> mujoco.MjModel:
    return build_model(cell)


@pytest.fixture(scope="session")
def paper_ik_model(cell: CellConfig) -> mujoco.MjModel:
    return build_ik_model(cell)


@pytest.fixture
def backend(cell: CellConfig, paper_model: mujoco.MjModel) -> MujocoBackend:
    b = MujocoBackend(cell, paper_model)
    yield b
    b.close()


@pytest.fixture
def make_loop(cell, paper_model, paper_ik_model):
    """make_loop(**config) -> (loop, backend) on a fresh twin of the paper's cell."""
    from sim import ControlLoop

    made = []

    def make(**config):
        b = MujocoBackend(cell, paper_model)
        loop = ControlLoop(cell, b, LoopConfig(**config), ik_model=paper_ik_model)
        made.append((loop, b))
        return loop, b

    yield make
    for loop, b in made:
        loop.stop()
        b.close()
