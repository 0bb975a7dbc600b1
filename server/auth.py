"""The API token: `REPLICA_API_TOKEN`, else a generated one kept in the data folder (0600)."""

from __future__ import annotations

import hmac
import os
import secrets
import stat
from pathlib import Path

from server.errors import SettingsError
from server.settings import Settings

TOKEN_FILE = "api_token"
MIN_TOKEN_CHARS = 16


def token_path(settings: Settings) -> Path:
    return settings.data_dir / TOKEN_FILE


def resolve_token(settings: Settings) -> tuple[str, bool]:
    """The bearer token and whether it was generated just now (print it once, then)."""
    if settings.api_token:
        return settings.api_token.strip(), False
    path = token_path(settings)
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        return _read(path), False
    token = secrets.token_urlsafe(32)
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")
        f.flush()
        os.fsync(f.fileno())
    return token, True


def _read(path: Path) -> str:
    mode = stat.S_IMODE(path.stat().st_mode)
    if mode & 0o077:
        # Someone widened it; narrow it again rather than serve a readable secret.
        path.chmod(0o600)
    token = path.read_text().strip()
    if len(token) < MIN_TOKEN_CHARS:
        raise SettingsError(
            f"api_token: {path} holds no valid token (delete it to generate a new one)"
        )
    return token


def token_matches(expected: str, authorization: str | None) -> bool:
    """Constant-time check of an `Authorization: Bearer <token>` header value."""
    if not authorization:
        return False
    scheme, _, given = authorization.partition(" ")
    if scheme.lower() != "bearer":
        return False
    return hmac.compare_digest(given.strip().encode(), expected.encode())
