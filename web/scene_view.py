"""The operator UI's 3D scene: the cell's meshes, keypoint spheres and labels, the primary
target frame, a target frame and error line per follower (built once, shared by every tab),
and their posing from the loop's snapshots (the UI's own thread, at `pose_rate_hz`).

A part of `web.ui.OperatorUI`: it owns the scene's nodes and what was last sent to them.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from web.posing import transform_points, transform_wxyz

KEYPOINT_COLOURS: dict[str, tuple[int, int, int]] = {
    "red": (220, 40, 40),
    "blue": (40, 90, 230),
    "green": (40, 180, 60),
    "yellow": (240, 210, 30),
}
"""The paper's keypoint colours; keypoints whose name carries none get them in this order."""

POSE_EPS = 1e-5
"""Pose changes below this [m] / [quaternion units] are not sent to the browsers."""


def keypoint_colour(name: str, index: int) -> tuple[int, int, int]:
    lowered = name.lower()
    for word, rgb in KEYPOINT_COLOURS.items():
        if word in lowered:
            return rgb
    palette = list(KEYPOINT_COLOURS.values())
    return palette[index % len(palette)]


class SceneView:
    """The shared scene: built once on the server, posed from snapshots (the UI's thread).

    meshes, poser: the cell's meshes and their poser (web/meshes.py, web/posing.py);
    pause: called between node updates so the control loop gets the GIL (the teleop port's
    `yield_to_loop`, when it has one).
    """

    def __init__(
        self,
        cell: Any,
        meshes: Any,
        poser: Any,
        T_world_ws: dict[str, np.ndarray],
        pause: Callable[[], None] | None = None,
    ) -> None:
        self.cell = cell
        self._meshes = meshes
        self._poser = poser
        self._T_world_ws = T_world_ws
        self._pause = pause or _no_pause
        self._server: Any = None
        self._asset_nodes: dict[str, Any] = {}
        self._static_posed: set[str] = set()
        self._pushed: dict[str, Any] = {}
        self._follower_nodes: dict[str, tuple[Any, Any]] = {}
        self._primary_frame: Any = None

    def build(self, server: Any) -> None:
        """Add the cell's nodes to `server`'s scene (every tab shares them)."""
        self._server = server
        server.gui.configure_theme(control_width="large", dark_mode=False)
        server.scene.set_up_direction("+z")
        # Shadows cost a software-rendered (headless, GPU-less) browser most of its frame.
        server.scene.configure_default_lights(enabled=True, cast_shadow=False)
        centre = _cell_centre(self.cell, self._T_world_ws)
        server.initial_camera.look_at = tuple(centre)
        server.initial_camera.position = tuple(centre + np.array([1.5, -1.1, 0.75]))
        poses = self._poser.pose({})
        for key, asset in self._meshes.assets.items():
            pose = poses[key]
            self._asset_nodes[key] = server.scene.add_batched_meshes_simple(
                f"/cell/{_node_name(key)}",
                vertices=asset.vertices,
                faces=asset.faces,
                batched_wxyzs=pose.wxyz,
                batched_positions=pose.positions,
                batched_colors=asset.rgb,
                opacity=None if asset.opacity >= 1.0 else asset.opacity,
                lod="off",
                cast_shadow=False,
                receive_shadow=False,
            )
            if all(g.static for g in self._meshes.geoms if g.asset == key):
                self._static_posed.add(key)
        for plane in self._meshes.planes:
            pos, wxyz = self._poser.geom_pose(plane.geom_id)
            hx, hy = plane.half_size_m
            server.scene.add_grid(
                f"/cell/planes/{_node_name(plane.name)}",
                width=2 * hx,
                height=2 * hy,
                cell_size=0.25,
                plane="xy",
                position=pos,
                wxyz=wxyz,
            )
        for arm in self.cell.arms:
            T = self._T_world_ws[arm.name]
            for i, (name, point) in enumerate(arm.keypoints.items()):
                p = transform_points(T, np.asarray(point, dtype=float))
                rgb = keypoint_colour(name, i)
                # Larger than the twin's target block and translucent, so both show.
                server.scene.add_icosphere(
                    f"/keypoints/{arm.name}/{name}",
                    radius=0.03,
                    color=rgb,
                    opacity=0.55,
                    position=p,
                    subdivisions=2,
                )
                server.scene.add_label(
                    f"/keypoints/{arm.name}/{name}/label",
                    f"{arm.name}: {name}",
                    position=(0.0, 0.0, 0.03),
                    font_screen_scale=0.8,
                )
        self._primary_frame = server.scene.add_frame(
            "/primary/target", axes_length=0.08, axes_radius=0.004, origin_radius=0.008
        )
        for follower in self.cell.followers:
            frame = server.scene.add_frame(
                f"/followers/{follower.name}/target",
                axes_length=0.08,
                axes_radius=0.004,
                origin_radius=0.008,
            )
            line = server.scene.add_line_segments(
                f"/followers/{follower.name}/error",
                points=np.zeros((1, 2, 3), dtype=np.float32),
                colors=(250, 120, 200),
                thickness=2.0,
                thickness_units="screen",
            )
            self._follower_nodes[follower.name] = (frame, line)

    def pose(self, snap: Any, also: Callable[[], None] | None = None) -> None:
        """Re-pose the arms, the primary target and the follower targets from `snap`; `also`
        runs inside the same atomic update (the tabs' gizmos)."""
        server = self._server
        if server is None:
            return
        joints = {
            name: np.asarray(robot.joint_positions, dtype=float)
            for name, robot in snap.robots.items()
            if robot.joint_positions is not None
        }
        pause = self._pause
        pause()
        poses = self._poser.pose(joints)
        with server.atomic():
            for key, node in self._asset_nodes.items():
                if key in self._static_posed:
                    continue
                pause()  # one node at a time between the loop's ticks (~50 us each)
                pose = poses[key]
                last = self._pushed.get(key)
                # A resting twin still jitters by ~1e-9: re-sending it would make every
                # browser re-render 30 times a second for nothing.
                if (
                    last is not None
                    and np.max(np.abs(last.positions - pose.positions)) < POSE_EPS
                    and np.max(np.abs(last.wxyz - pose.wxyz)) < POSE_EPS
                ):
                    continue
                self._pushed[key] = pose
                node.batched_positions = pose.positions
                node.batched_wxyzs = pose.wxyz
            pause()
            primary = snap.robots.get(self.cell.primary.name)
            T = self._T_world_ws[self.cell.primary.name]
            if primary is not None and all_finite(primary.target_position):
                self._primary_frame.visible = True
                self._primary_frame.position = transform_points(T, primary.target_position)
                if all_finite(primary.target_wxyz):
                    self._primary_frame.wxyz = transform_wxyz(T, primary.target_wxyz)
            else:
                self._primary_frame.visible = False
            if also is not None:
                also()
            for name, (frame, line) in self._follower_nodes.items():
                pause()
                robot = snap.robots.get(name)
                if robot is None or not all_finite(robot.target_position):
                    frame.visible = line.visible = False
                    continue
                frame.visible = True
                T = self._T_world_ws[name]
                target = transform_points(T, np.asarray(robot.target_position, float))
                frame.position = target
                if all_finite(robot.target_wxyz):
                    frame.wxyz = transform_wxyz(T, np.asarray(robot.target_wxyz, float))
                if not all_finite(robot.actual_position):
                    line.visible = False
                    continue
                actual = transform_points(T, np.asarray(robot.actual_position, float))
                # Rounded to 0.1 mm so a resting twin sends nothing.
                line.points = np.round(np.stack([target, actual])[None], 4).astype(np.float32)
                line.visible = True


def _no_pause() -> None:
    return None


def all_finite(a: Any) -> bool:
    return a is not None and bool(np.all(np.isfinite(np.asarray(a, dtype=float))))


def _cell_centre(cell: Any, T_world_ws: dict[str, np.ndarray]) -> np.ndarray:
    """Mean of every keypoint in the world (the arms' bases when there are none)."""
    points = [
        transform_points(T_world_ws[arm.name], np.asarray(p, dtype=float))
        for arm in cell.arms
        for p in arm.keypoints.values()
    ]
    if not points:
        points = [np.asarray(arm.T_world_base)[:3, 3] + (0.4, 0.0, 0.3) for arm in cell.arms]
    return np.mean(points, axis=0)


def _node_name(key: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in key)
