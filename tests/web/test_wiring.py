"""`server.ui_wiring`: the ports over the real services (real SQLite, real fits), no browser."""

from __future__ import annotations

import numpy as np
import pytest

from server.errors import ServerError
from server.ui_wiring import MapAdapter, TeleopAdapter, ui_config
from web.ports import MapPort, TeleopPort


@pytest.fixture
def services(tmp_path):
    from server.app import build_services
    from server.demo import load_demo
    from server.settings import load_settings

    settings = load_settings(
        data_dir=tmp_path, api_token="wiring-tests-token-0123456789", loop=False, ui=False
    )
    svc = build_services(settings)
    svc.store.open()
    try:
        load_demo(svc)
        yield svc
    finally:
        svc.store.close()


def test_adapters_satisfy_the_ports(services):
    assert isinstance(TeleopAdapter(services), TeleopPort)
    assert isinstance(MapAdapter(services), MapPort)


def test_targets_go_through_the_teleop_service(services):
    teleop = TeleopAdapter(services)
    assert teleop.operator_target() is None
    teleop.set_primary_target(np.array([0.6, 0.3, 1.1]), np.array([0.0, 1.0, 0.0, 0.0]))
    p, q = teleop.operator_target()
    np.testing.assert_allclose(p, (0.6, 0.3, 1.1))
    np.testing.assert_allclose(q, (0.0, 1.0, 0.0, 0.0))
    state = services.teleop.state()
    assert state.primary_target.position == (0.6, 0.3, 1.1)
    # The same validation as the REST route: outside the box is refused, with the field.
    with pytest.raises(ServerError, match="position"):
        teleop.set_primary_target(np.array([5.0, 0.3, 1.1]), np.array([1.0, 0, 0, 0]))


def test_snapshot_without_a_loop_has_the_snapshot_shape(services):
    teleop = TeleopAdapter(services)
    teleop.set_primary_target(np.array([0.6, 0.3, 1.1]), np.array([0.0, 1.0, 0.0, 0.0]))
    snap = teleop.snapshot()
    assert not snap.engaged and not snap.estop
    primary = snap.robots["left_arm"]
    np.testing.assert_allclose(primary.target_position, (0.6, 0.3, 1.1))
    follower = snap.robots["right_arm"]
    fitted = services.maps.get_map(follower.map_id)
    np.testing.assert_allclose(follower.target_position, fitted.position(np.array([0.6, 0.3, 1.1])))
    assert follower.joint_positions is None
    teleop.estop()
    assert teleop.snapshot().estop
    with pytest.raises(ServerError, match="no control loop"):
        teleop.set_gripper("right_arm", 1.0)


def test_refit_switches_the_follower_and_reuses_fresh_maps(services):
    maps = MapAdapter(services)
    assert {"diff", "rdiff", "tadiff"} <= set(maps.methods())
    demo = maps.active("right_arm")
    assert demo.method == "tadiff" and demo.report["error_max_m"] is not None
    switched = maps.refit("right_arm", "rdiff")
    assert switched.method == "rdiff" and switched.map_id != demo.map_id
    assert services.teleop.assignments()["right_arm"] == switched.map_id
    assert switched.quality["max_gradient"] > 0
    p = np.array([0.6, 0.3, 1.15])
    assert np.linalg.norm(switched.map.position(p) - demo.map.position(p)) > 1e-4
    # Back to TA-DIFF: the stored, fresh demo map is reused, not fitted again.
    back = maps.refit("right_arm", "tadiff")
    assert back.map_id == demo.map_id
    assert len(services.maps.list()) == 2


def test_refit_of_an_unknown_follower_names_it(services):
    with pytest.raises(ServerError, match="'nobody'"):
        MapAdapter(services).refit("nobody", "diff")


def test_ui_config_follows_the_settings(services):
    config = ui_config(services.settings)
    assert config.port == services.settings.ui_port
    assert config.host == services.settings.host
    assert config.workspace_lo_m == tuple(services.settings.control.workspace_lo_m)
    assert config.gradient_cap == services.settings.control.max_gradient
