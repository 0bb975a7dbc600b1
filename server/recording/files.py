"""Naming episodes on the command line: a recording id (its file in the data folder) or the
path of an MCAP file."""

from __future__ import annotations

from pathlib import Path

from server.errors import InvalidInputError, NotFoundError


def episode_path(spec: str, data_dir: Path) -> Path:
    """The MCAP file `spec` names: an existing path, or a recording id (e.g. "3") whose file
    is `<data_dir>/recordings/000003-<name>.mcap`."""
    path = Path(spec)
    if path.suffix == ".mcap" or path.exists():
        if not path.is_file():
            raise NotFoundError(f"episode: file {spec} does not exist", field="episodes")
        return path
    try:
        rec_id = int(spec)
    except ValueError:
        raise InvalidInputError(
            f"episode: {spec!r} is neither a recording id nor an .mcap file", field="episodes"
        ) from None
    found = sorted((Path(data_dir) / "recordings").glob(f"{rec_id:06d}-*.mcap"))
    if not found:
        raise NotFoundError(
            f"episode: recording {rec_id} has no file in {Path(data_dir) / 'recordings'}",
            field="episodes",
        )
    return found[0]


def episode_paths(specs: list[str], data_dir: Path) -> list[Path]:
    """Each of `specs` (ids or paths; also comma-separated) as an MCAP path."""
    out = []
    for spec in specs:
        out.extend(episode_path(s, data_dir) for s in spec.split(",") if s)
    return out
