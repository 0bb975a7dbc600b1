"""Every name sim exports imports, and LoopConfig mirrors the server's LoopSettings."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import sim
from server.settings import LoopSettings
from sim import LoopConfig, SimError


def test_every_exported_name_imports():
    for name in sim.__all__:
        assert getattr(sim, name) is not None, name


def test_loop_config_mirrors_loop_settings():
    settings = LoopSettings()
    config = LoopConfig(**settings.model_dump())
    for name in LoopSettings.model_fields:
        assert name in LoopConfig.field_names(), name
        assert getattr(config, name) == pytest.approx(getattr(settings, name)), name
    # The defaults agree too, so a LoopConfig() behaves like the server's default.
    assert LoopConfig() == config


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"rate_hz": 0}, "rate_hz"),
        ({"kp": float("nan")}, "kp"),
        ({"max_speed_mps": -1}, "max_speed_mps"),
        ({"blend_s": -0.1}, "blend_s"),
        ({"workspace_lo_m": (1, 0, 0), "workspace_hi_m": (0.5, 1, 1)}, "workspace_lo_m"),
        ({"workspace_hi_m": (1, 1)}, "workspace_hi_m"),
        ({"rate_hz": 5000}, "rate_hz"),
    ],
)
def test_loop_config_rejects_bad_values(kwargs, message):
    with pytest.raises(SimError, match=message):
        LoopConfig(**kwargs)


def test_snapshots_are_immutable(make_loop):
    loop, _ = make_loop()
    s = loop.run_ticks(3)
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.engaged = True  # type: ignore[misc]
    r = s.robots["left_arm"]
    with pytest.raises(ValueError):
        r.joint_positions[0] = 1.0
    with pytest.raises(TypeError):
        s.robots["x"] = r  # type: ignore[index]
    assert s.seq == 3 and s.loop_time_s == pytest.approx(2 * 0.002)
    assert s.primary == "left_arm"
    assert np.all(np.isfinite(r.actual_position))
