"""Fixtures of the interop suite: the real bridge and the DDS driver as processes on loopback.

Run by `bash scripts/interop.sh` (which builds the bridge and installs cyclonedds); a missing
build fails these tests with how to build it, it never skips them.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from server.bench.ros2_bridge import Child, private_domain, start_bridge, start_driver
from tests.sim.test_zenoh_backend import free_endpoint


class Cell:
    """One DDS domain with a bridge (router on `endpoint`) and a driver, restartable."""

    def __init__(self, tmp_path: Path, namespace: str = "/") -> None:
        self.endpoint = free_endpoint()
        self.domain = private_domain()
        self.namespace = namespace
        self.record = tmp_path / "driver-record.json"
        self.children: list[Child] = []
        self.bridge: Child | None = None
        self.driver: Child | None = None

    def start_bridge(self) -> Child:
        self.bridge = start_bridge(self.endpoint, self.domain, namespace=self.namespace)
        self.children.append(self.bridge)
        return self.bridge

    def start_driver(self, *extra: str) -> Child:
        self.driver = start_driver(self.domain, extra=extra, record=self.record)
        self.children.append(self.driver)
        return self.driver

    def stop_driver(self) -> dict[str, Any]:
        """Stop the driver (SIGTERM) and return its record: decoded commands and counters."""
        assert self.driver is not None
        code = self.driver.stop()
        assert code == 0, "".join(self.driver.lines)[-3000:]
        return json.loads(self.record.read_text())

    def stop_all(self) -> None:
        for child in reversed(self.children):
            child.stop()


@pytest.fixture
def dds_cell(tmp_path) -> Iterator[Callable[..., Cell]]:
    """`dds_cell(namespace="/")`: a new Cell; everything it started is stopped afterwards."""
    made: list[Cell] = []

    def make(namespace: str = "/") -> Cell:
        cell = Cell(tmp_path, namespace)
        made.append(cell)
        return cell

    try:
        yield make
    finally:
        for cell in made:
            cell.stop_all()
