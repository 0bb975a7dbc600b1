"""A figure of an episode's channels, read back from its MCAP file (for docs and reviews)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from server.recording.reader import load_episode, read_mcap


def plot_episode(path: Path, out: Path, robot: str | None = None) -> Path:
    """PNG of: the primary target and `robot`'s mapped target, its TCP tracking error, its
    joint positions and commanded joint velocities, with the clutch events marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = load_episode(path)
    raw = read_mcap(path)
    if robot is None:
        robot = next((r for r in ep.arms if r != _primary(raw)), next(iter(ep.arms)))
    arm = ep.arms[robot]
    t = ep.t_s - ep.t_s[0]
    fig, axes = plt.subplots(4, 1, figsize=(9, 10), sharex=True)
    for i, c in enumerate("xyz"):
        axes[0].plot(t, ep.primary_p[:, i], "--", lw=1, label=f"primary target {c}")
        axes[0].plot(t, arm.target_p[:, i], lw=1.5, label=f"{robot} mapped target {c}")
    axes[0].set_ylabel("position [m]")
    axes[0].legend(ncol=2, fontsize=7, loc="upper right")
    err = np.linalg.norm(arm.tcp_p - arm.target_p, axis=1) * 1e3
    axes[1].plot(t, err, lw=1)
    axes[1].set_ylabel(f"{robot}\n|TCP - target| [mm]")
    for j in range(arm.q.shape[1]):
        axes[2].plot(t, arm.q[:, j], lw=1, label=f"q{j}")
        axes[3].plot(t, arm.cmd[:, j], lw=1, label=f"q{j}")
    axes[2].set_ylabel("joint positions [rad]")
    axes[3].set_ylabel("commanded joint\nvelocities [rad/s]")
    axes[3].set_xlabel("time [s] (MCAP log time from the first tick)")
    axes[2].legend(ncol=6, fontsize=7, loc="upper right")
    t0_ns = raw.messages["/loop"][0][0]
    colours = {"clutch": "green", "estop": "red", "fault": "orange"}
    seen: set[str] = set()
    for log_ns, ev in raw.messages.get("/events", []):
        kind = ev["kind"]
        if kind not in colours:
            continue
        x = (log_ns - t0_ns) * 1e-9
        label = f"{kind} event" if kind not in seen else None
        seen.add(kind)
        for k, ax in enumerate(axes):
            ax.axvline(x, color=colours[kind], lw=0.8, ls=":", label=label if k == 1 else None)
    if seen:
        axes[1].legend(fontsize=7, loc="upper right")
    rate = ep.frames / ep.duration_s if ep.duration_s > 0 else float("nan")
    fig.suptitle(
        f"{Path(path).name}: {ep.frames} ticks over {ep.duration_s:.1f} s ({rate:.0f} Hz), "
        f"every channel one message per tick",
        fontsize=10,
    )
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def _primary(raw) -> str:  # type: ignore[no-untyped-def]
    msgs = raw.messages.get("/primary_target", [])
    if msgs:
        return str(msgs[0][1]["frame_id"]).split("/")[0]
    return ""
