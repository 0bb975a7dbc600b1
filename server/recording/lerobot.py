"""LeRobotDataset v3.0 export of recorded episodes, one robot at a time.

One demonstration on the primary is a demonstration for every follower, in its own
workspace: exporting the same episodes with `--robot right_arm` and with `--robot left_arm`
gives two datasets. Per frame (resampled from the loop's ticks to `fps` by holding the last
tick at or before each frame time):

- `observation.state` (7,): the arm's 6 joint positions [rad] and its gripper closure [0, 1];
- `action` (7,): the 6 joint **velocities** the loop commanded [rad/s] and the gripper
  command [0, 1] (the measured closure before the first command): replica drives arms by
  joint velocity, so that is what a policy trained on it should output;
- `observation.target_pose` (7,): the mapped target (x, y, z [m], qw, qx, qy, qz) in the
  arm's workspace frame (the arm's own pose where no target existed yet);
- `observation.tcp_pose` (7,): the measured TCP pose, same layout;
- `timestamp`, `frame_index`, `episode_index`, `index`, `task_index`;
- `observation.images.<camera>`: the twin rendered offscreen at the recorded joint
  positions of every recorded arm, H.264 mp4 under `videos/`.

Layout (LeRobot's v3 paths): meta/info.json, meta/stats.json, meta/tasks.parquet,
meta/episodes/chunk-000/file-000.parquet, data/chunk-000/file-000.parquet,
videos/observation.images.<camera>/chunk-000/file-000.mp4.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from server.errors import InvalidInputError, NotFoundError
from server.recording.reader import Episode, load_episode

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
JOINTS = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
POSE_NAMES = ["x", "y", "z", "qw", "qx", "qy", "qz"]
VECTOR_FEATURES = {
    "observation.state": [f"{j}.pos" for j in JOINTS] + ["gripper.pos"],
    "action": [f"{j}.vel" for j in JOINTS] + ["gripper.pos"],
    "observation.target_pose": POSE_NAMES,
    "observation.tcp_pose": POSE_NAMES,
}
INDEX_FEATURES = ("frame_index", "episode_index", "index", "task_index")


@dataclass(frozen=True)
class ExportResult:
    """What `export_lerobot` wrote: out folder, frames per episode, cameras, seconds taken."""

    out: Path
    robot: str
    fps: int
    episode_frames: tuple[int, ...]
    cameras: tuple[str, ...]
    export_s: float

    @property
    def total_frames(self) -> int:
        return sum(self.episode_frames)


def frame_times(episode: Episode, fps: int) -> np.ndarray:
    """The frame times [s from the first tick]: every 1/fps over the episode."""
    n = int(np.floor(episode.duration_s * fps + 1e-9)) + 1
    return np.arange(n) / fps


def _hold(t_ticks: np.ndarray, t_frames: np.ndarray) -> np.ndarray:
    """Index of the last tick at or before each frame time."""
    i = np.searchsorted(t_ticks, t_frames + 1e-9, side="right") - 1
    return np.clip(i, 0, len(t_ticks) - 1)


def _fill(values: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    out = np.array(values, dtype=float)
    bad = ~np.isfinite(out)
    out[bad] = np.broadcast_to(fallback, out.shape)[bad]
    return out


def episode_rows(episode: Episode, robot: str, fps: int) -> dict[str, np.ndarray]:
    """The vector features of `robot` at `fps`: name -> (frames, 7) float32, plus
    "timestamp" (frames,) and "ticks" (the tick index each frame holds)."""
    if robot not in episode.arms:
        raise NotFoundError(
            f"robot: {robot!r} was not recorded in this episode (it has {list(episode.arms)})",
            field="robot",
        )
    arm = episode.arms[robot]
    t = episode.t_s - episode.t_s[0]
    times = frame_times(episode, fps)
    k = _hold(t, times)
    gripper = np.nan_to_num(arm.gripper[k], nan=0.0)
    tcp = np.hstack([arm.tcp_p[k], arm.tcp_q[k]])
    tcp = _fill(tcp, np.array([0, 0, 0, 1.0, 0, 0, 0]))
    target = _fill(np.hstack([arm.target_p[k], arm.target_q[k]]), tcp)
    cmd = np.nan_to_num(arm.cmd[k], nan=0.0)
    grip_cmd = _fill(arm.gripper_cmd[k], gripper)
    return {
        "observation.state": np.hstack([np.nan_to_num(arm.q[k]), gripper[:, None]]).astype(
            np.float32
        ),
        "action": np.hstack([cmd, grip_cmd[:, None]]).astype(np.float32),
        "observation.target_pose": target.astype(np.float32),
        "observation.tcp_pose": tcp.astype(np.float32),
        "timestamp": times.astype(np.float32),
        "ticks": k,
    }


def _stats(values: np.ndarray) -> dict[str, list[Any]]:
    v = np.asarray(values, dtype=np.float64)
    if v.ndim == 1:
        v = v[:, None]
    q = np.quantile(v, [0.01, 0.10, 0.50, 0.90, 0.99], axis=0)
    return {
        "min": v.min(axis=0).tolist(),
        "max": v.max(axis=0).tolist(),
        "mean": v.mean(axis=0).tolist(),
        "std": v.std(axis=0).tolist(),
        "count": [len(v)],
        "q01": q[0].tolist(),
        "q10": q[1].tolist(),
        "q50": q[2].tolist(),
        "q90": q[3].tolist(),
        "q99": q[4].tolist(),
    }


class _Renderer:
    """Offscreen renders of the twin at recorded joint positions."""

    def __init__(self, cell: Any, width: int, height: int) -> None:
        import mujoco

        from sim.capture.twin import TwinRenderer
        from sim.scene import GRIPPER_CLOSED_RAD, build_model

        self.model = build_model(cell)
        self.data = mujoco.MjData(self.model)
        self.renderer = TwinRenderer(self.model, width, height)
        self._mujoco = mujoco
        self._qadr = {
            a.name: np.array([self.model.joint(f"{a.name}/{j}").qposadr[0] for j in a.joint_names])
            for a in cell.arms
        }
        self._grip = {}
        for a in cell.arms:
            with contextlib.suppress(KeyError):
                self._grip[a.name] = self.model.joint(f"{a.name}/gripper/finger_joint").qposadr[0]
        self._closed = GRIPPER_CLOSED_RAD
        self.data.qpos[:] = self.model.key("home").qpos

    def cameras(self) -> tuple[str, ...]:
        return tuple(self.model.camera(i).name for i in range(self.model.ncam))

    def render(self, episode: Episode, tick: int, camera: str) -> np.ndarray:
        for name, arm in episode.arms.items():
            adr = self._qadr.get(name)
            q = arm.q[tick]
            if adr is not None and np.isfinite(q).all():
                self.data.qpos[adr] = q
            g = self._grip.get(name)
            if g is not None and np.isfinite(arm.gripper[tick]):
                self.data.qpos[g] = arm.gripper[tick] * self._closed
        self._mujoco.mj_forward(self.model, self.data)
        return self.renderer.render(self.data, camera)

    def close(self) -> None:
        self.renderer.close()


class Mp4Writer:
    """H.264 (yuv420p) mp4 of RGB frames, one per 1/fps, encoded as they come."""

    def __init__(self, path: Path, width: int, height: int, fps: int) -> None:
        import av

        path.parent.mkdir(parents=True, exist_ok=True)
        self._av = av
        self.container = av.open(str(path), mode="w")
        self.stream = self.container.add_stream("libx264", rate=fps)
        self.stream.width, self.stream.height = width, height
        self.stream.pix_fmt = "yuv420p"
        self.stream.time_base = Fraction(1, fps)
        self.stream.options = {"preset": "veryfast", "crf": "23", "g": "2"}
        self.frames = 0
        # Image statistics from a subsample of pixels (every 7th of every frame).
        self._samples: list[np.ndarray] = []

    def add(self, img: np.ndarray) -> None:
        frame = self._av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
        frame.pts = self.frames
        self.frames += 1
        for packet in self.stream.encode(frame):
            self.container.mux(packet)
        self._samples.append(img.reshape(-1, 3)[::97].copy())

    def close(self) -> dict[str, list[Any]]:
        """Finish the file; returns the image statistics (per channel, in [0, 1], (3, 1, 1))."""
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()
        px = np.concatenate(self._samples).astype(np.float64) / 255.0
        st = _stats(px)
        return {k: (v if k == "count" else [[[x]] for x in v]) for k, v in st.items()}


def cell_from_dict(d: dict[str, Any]) -> Any:
    """The `sim.CellConfig` a recording's cell.json describes."""
    from sim.config import ArmConfig, CellConfig

    try:
        arms = tuple(
            ArmConfig(
                name=a["name"],
                role=a["role"],
                T_world_base=np.array(a["T_world_base"]),
                T_world_workspace=np.array(a["T_world_workspace"]),
                keypoints={k: np.array(v) for k, v in a.get("keypoints", {}).items()},
                joint_names=tuple(a["joint_names"]),
                home_q=np.array(a["home_q"]),
            )
            for a in d["arms"]
        )
    except (KeyError, TypeError) as exc:
        raise InvalidInputError(f"cell.json: missing or malformed field {exc}") from None
    return CellConfig(arms=arms)


def export_lerobot(
    episodes: Sequence[Path],
    robot: str,
    out: Path,
    *,
    fps: int = 30,
    cameras: Sequence[str] | None = None,
    image_size: tuple[int, int] = (320, 240),
    videos: bool = True,
    overwrite: bool = False,
    progress: Callable[[str], None] | None = None,
) -> ExportResult:
    """Write the LeRobot v3 dataset of `robot` from the MCAP `episodes` into `out`.

    cameras: the twin's cameras to render (default: the robot's `<robot>/front`); their
    feature key is the camera name after its "<arm>/" prefix. image_size: (width, height).
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    t0 = time.perf_counter()
    if not isinstance(fps, int) or not 1 <= fps <= 1000:
        raise InvalidInputError(f"fps: must be an integer in [1, 1000], got {fps!r}", field="fps")
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise InvalidInputError(f"out: {out} exists and is not empty", field="out")
        shutil.rmtree(out)
    if not episodes:
        raise InvalidInputError("episodes: name at least one episode", field="episodes")
    loaded = [load_episode(Path(p)) for p in episodes]
    tasks: list[str] = []
    for ep in loaded:
        task = ep.metadata.get("episode", {}).get("task") or "teleoperation"
        if task not in tasks:
            tasks.append(task)

    renderer = None
    cams: tuple[str, ...] = ()
    if videos:
        cell_json = loaded[0].attachments.get("cell.json")
        if cell_json is None:
            raise InvalidInputError("episodes: the first episode has no cell.json attachment")
        renderer = _Renderer(cell_from_dict(json.loads(cell_json)), *image_size)
        cams = tuple(cameras) if cameras else (f"{robot}/front",)
        missing = [c for c in cams if c not in renderer.cameras()]
        if missing:
            renderer.close()
            raise NotFoundError(
                f"cameras: {missing} are not cameras of the twin {list(renderer.cameras())}",
                field="cameras",
            )
    keys = {c: "observation.images." + c.split("/")[-1] for c in cams}

    columns: dict[str, list[np.ndarray]] = {k: [] for k in VECTOR_FEATURES}
    columns.update({k: [] for k in ("timestamp", *INDEX_FEATURES)})
    w, h = image_size
    mp4 = {
        c: Mp4Writer(
            out / VIDEO_PATH.format(video_key=keys[c], chunk_index=0, file_index=0), w, h, fps
        )
        for c in cams
    }
    image_stats: dict[str, Any] = {}
    ep_rows = []
    start = 0
    try:
        for e, ep in enumerate(loaded):
            rows = episode_rows(ep, robot, fps)
            n = len(rows["timestamp"])
            for k in VECTOR_FEATURES:
                columns[k].append(rows[k])
            columns["timestamp"].append(rows["timestamp"])
            columns["frame_index"].append(np.arange(n))
            columns["episode_index"].append(np.full(n, e))
            columns["index"].append(start + np.arange(n))
            task = ep.metadata.get("episode", {}).get("task") or "teleoperation"
            columns["task_index"].append(np.full(n, tasks.index(task)))
            for cam in cams:
                assert renderer is not None
                for j, tick in enumerate(rows["ticks"]):
                    mp4[cam].add(renderer.render(ep, int(tick), cam))
                    if progress is not None and j % 100 == 0:
                        progress(f"episode {e}: {cam} frame {j}/{n}")
            ep_rows.append((e, task, n, start, rows))
            start += n
        image_stats = {keys[c]: m.close() for c, m in mp4.items()}
    finally:
        if renderer is not None:
            renderer.close()

    data = {k: np.concatenate(v) for k, v in columns.items()}
    total = len(data["index"])
    fields = []
    arrays = []
    for k in VECTOR_FEATURES:
        arr = data[k].astype(np.float32)
        arrays.append(pa.FixedSizeListArray.from_arrays(pa.array(arr.ravel()), arr.shape[1]))
        fields.append(pa.field(k, pa.list_(pa.float32(), arr.shape[1])))
    arrays.append(pa.array(data["timestamp"].astype(np.float32)))
    fields.append(pa.field("timestamp", pa.float32()))
    for k in INDEX_FEATURES:
        arrays.append(pa.array(data[k].astype(np.int64)))
        fields.append(pa.field(k, pa.int64()))
    table = pa.Table.from_arrays(arrays, schema=pa.schema(fields))
    data_file = out / DATA_PATH.format(chunk_index=0, file_index=0)
    data_file.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, data_file)

    features: dict[str, Any] = {
        k: {"dtype": "float32", "shape": [len(names)], "names": names}
        for k, names in VECTOR_FEATURES.items()
    }
    for cam in cams:
        features[keys[cam]] = {
            "dtype": "video",
            "shape": [h, w, 3],
            "names": ["height", "width", "channels"],
            "info": {
                "video.height": h,
                "video.width": w,
                "video.codec": "h264",
                "video.pix_fmt": "yuv420p",
                "video.is_depth_map": False,
                "video.fps": fps,
                "video.channels": 3,
                "has_audio": False,
            },
        }
    features["timestamp"] = {"dtype": "float32", "shape": [1], "names": None}
    for k in INDEX_FEATURES:
        features[k] = {"dtype": "int64", "shape": [1], "names": None}
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": f"replica_ur5e ({robot})",
        "total_episodes": len(loaded),
        "total_frames": total,
        "total_tasks": len(tasks),
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 500,
        "fps": fps,
        "splits": {"train": f"0:{len(loaded)}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if cams else None,
        "features": features,
    }
    meta = out / "meta"
    meta.mkdir(parents=True, exist_ok=True)
    (meta / "info.json").write_text(json.dumps(info, indent=2))

    stats: dict[str, Any] = {k: _stats(data[k]) for k in (*VECTOR_FEATURES, "timestamp")}
    stats.update({k: _stats(data[k]) for k in INDEX_FEATURES})
    stats.update(image_stats)
    (meta / "stats.json").write_text(json.dumps(stats, indent=2))

    # tasks.parquet: the task text is the (pandas) index, task_index the column.
    tasks_table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64())})
    tasks_table = tasks_table.append_column("task", pa.array(tasks, pa.string()))
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": None},
        ],
        "pandas_version": "2.2.0",
    }  # fmt: skip
    tasks_table = tasks_table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)})
    pq.write_table(tasks_table, meta / "tasks.parquet")

    ep_cols: dict[str, list[Any]] = {
        "episode_index": [],
        "tasks": [],
        "length": [],
        "data/chunk_index": [],
        "data/file_index": [],
        "dataset_from_index": [],
        "dataset_to_index": [],
        "meta/episodes/chunk_index": [],
        "meta/episodes/file_index": [],
    }
    for cam in cams:
        for suffix in ("chunk_index", "file_index", "from_timestamp", "to_timestamp"):
            ep_cols[f"videos/{keys[cam]}/{suffix}"] = []
    for e, task, n, first, _rows in ep_rows:
        ep_cols["episode_index"].append(e)
        ep_cols["tasks"].append([task])
        ep_cols["length"].append(n)
        ep_cols["data/chunk_index"].append(0)
        ep_cols["data/file_index"].append(0)
        ep_cols["dataset_from_index"].append(first)
        ep_cols["dataset_to_index"].append(first + n)
        ep_cols["meta/episodes/chunk_index"].append(0)
        ep_cols["meta/episodes/file_index"].append(0)
        for cam in cams:
            k = keys[cam]
            ep_cols[f"videos/{k}/chunk_index"].append(0)
            ep_cols[f"videos/{k}/file_index"].append(0)
            ep_cols[f"videos/{k}/from_timestamp"].append(first / fps)
            ep_cols[f"videos/{k}/to_timestamp"].append((first + n) / fps)
    ep_file = out / EPISODES_PATH.format(chunk_index=0, file_index=0)
    ep_file.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(ep_cols), ep_file)

    return ExportResult(
        out=out,
        robot=robot,
        fps=fps,
        episode_frames=tuple(n for _, _, n, _, _ in ep_rows),
        cameras=tuple(keys[c] for c in cams),
        export_s=time.perf_counter() - t0,
    )
