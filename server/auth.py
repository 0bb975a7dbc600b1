"""Who a request is: the bootstrap API token (`REPLICA_API_TOKEN`, else a generated one kept
in the data folder, mode 0600), account API tokens and login sessions; login rate limits.

Every secret is compared in constant time (`hmac.compare_digest`) or looked up by its
SHA-256 digest, never compared as plain text.
"""

from __future__ import annotations

import hmac
import os
import secrets
import stat
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

from server.accounts import BOOTSTRAP_ACCOUNT, Accounts, Role, digest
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


# principals, sessions, login limits ---------------------------------------------------------
SESSION_COOKIE = "replica_session"
# Account tokens and sessions are looked up in the database at most this often per secret:
# a request stream at 100 Hz costs no query each; a revocation in this process clears it at
# once, one made by another process (`replica users remove`) within this time.
CACHE_S = 2.0


@dataclass(frozen=True)
class Principal:
    """Who a request acts as. via: "bootstrap" (the API token), "token" or "session"."""

    name: str
    role: Role
    via: str
    secret_digest: str | None = None
    expires_at: float | None = None

    def allows(self, needed: Role) -> bool:
        return self.role.allows(needed)


class Authenticator:
    """Bearer tokens and session ids -> Principal (None: not authenticated)."""

    def __init__(self, accounts: Accounts, bootstrap_token: str) -> None:
        self.accounts = accounts
        self._bootstrap = bootstrap_token.encode()
        self._cache: dict[str, tuple[Principal, float]] = {}
        self._lock = threading.Lock()

    def bearer(self, token: str | None) -> Principal | None:
        if not token:
            return None
        token = token.strip()
        if hmac.compare_digest(token.encode(), self._bootstrap):
            return Principal(BOOTSTRAP_ACCOUNT, Role.ADMIN, "bootstrap")
        return self._cached(token, "token")

    def session(self, secret: str | None) -> Principal | None:
        if not secret:
            return None
        return self._cached(secret, "session")

    def forget(self, secret: str | None = None) -> None:
        """Drop one cached secret (logout), or all of them (a revocation or role change)."""
        with self._lock:
            if secret is None:
                self._cache.clear()
            else:
                self._cache.pop(digest(secret), None)

    def _cached(self, secret: str, via: str) -> Principal | None:
        key = digest(secret)
        now = time.monotonic()
        with self._lock:
            hit = self._cache.get(key)
        if hit is not None and hit[1] > now and hit[0].via == via:
            p = hit[0]
            if p.expires_at is None or p.expires_at > time.time():
                return p
        principal = self._lookup(secret, via, key)
        with self._lock:
            if principal is None:
                self._cache.pop(key, None)
            else:
                if len(self._cache) > 10_000:
                    self._cache.clear()
                self._cache[key] = (principal, now + CACHE_S)
        return principal

    def _lookup(self, secret: str, via: str, key: str) -> Principal | None:
        if via == "token":
            account = self.accounts.token_account(secret)
            return None if account is None else Principal(account.name, account.role, via, key)
        found = self.accounts.session_account(secret)
        if found is None:
            return None
        account, expires_at = found
        return Principal(account.name, account.role, via, key, expires_at)


class LoginLimiter:
    """At most `max_failures` failed logins per client address within `window_s`."""

    def __init__(self, max_failures: int, window_s: float) -> None:
        self.max_failures = max_failures
        self.window_s = window_s
        self._failures: dict[str, deque[float]] = {}
        self._lock = threading.Lock()

    def retry_after_s(self, client: str) -> float:
        """0 when `client` may try now, else how long until it may [s]."""
        now = time.monotonic()
        with self._lock:
            seen = self._failures.get(client)
            if not seen:
                return 0.0
            while seen and seen[0] <= now - self.window_s:
                seen.popleft()
            if len(seen) < self.max_failures:
                return 0.0
            return max(0.001, seen[0] + self.window_s - now)

    def failed(self, client: str) -> None:
        with self._lock:
            if len(self._failures) > 100_000:
                self._failures.clear()
            self._failures.setdefault(client, deque()).append(time.monotonic())

    def succeeded(self, client: str) -> None:
        with self._lock:
            self._failures.pop(client, None)
