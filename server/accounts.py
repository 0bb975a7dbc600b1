"""Accounts, roles, API tokens and login sessions, in the replica database.

Passwords are stored as scrypt hashes (hashlib, no extra dependency); API tokens and session
ids are random 256-bit strings stored only as their SHA-256 digest (they carry their own
entropy, so a slow hash adds nothing), and compared by looking the digest up.
"""

from __future__ import annotations

import base64
import enum
import hashlib
import hmac
import secrets
import sqlite3
import time
from dataclasses import dataclass

from server.errors import ConflictError, InvalidInputError, NotFoundError
from server.store import Store
from server.validation import check_name

BOOTSTRAP_ACCOUNT = "admin"
MIN_PASSWORD_CHARS = 8
MAX_PASSWORD_CHARS = 1024
# scrypt cost: N=2^14, r=8 (16 MiB, ~40 ms here); the parameters are stored with each hash.
_SCRYPT_N, _SCRYPT_R, _SCRYPT_P = 1 << 14, 8, 1


class Role(enum.StrEnum):
    """What an account may do; each role may do everything the ones before it may."""

    OBSERVER = "observer"  # sees everything, may press E-STOP
    OPERATOR = "operator"  # also takes control, engages, drives, assigns maps, refits
    ADMIN = "admin"  # also edits workspaces, cameras and users

    @property
    def rank(self) -> int:
        return list(Role).index(self)

    def allows(self, needed: Role) -> bool:
        return self.rank >= needed.rank

    @classmethod
    def parse(cls, value: object, field: str = "role") -> Role:
        try:
            return cls(str(value))
        except ValueError:
            names = ", ".join(r.value for r in cls)
            raise InvalidInputError(
                f"{field}: must be one of {names} (got {value!r})", field=field
            ) from None


@dataclass(frozen=True)
class Account:
    id: int
    name: str
    role: Role
    has_password: bool
    created_at: float


@dataclass(frozen=True)
class TokenInfo:
    id: int
    account: str
    label: str
    created_at: float
    revoked_at: float | None


# passwords -----------------------------------------------------------------------------------
def hash_password(password: str) -> str:
    check_password(password)
    salt = secrets.token_bytes(16)
    digest = _scrypt(password, salt, _SCRYPT_N, _SCRYPT_R, _SCRYPT_P)
    return f"scrypt${_SCRYPT_N}${_SCRYPT_R}${_SCRYPT_P}${_b64(salt)}${_b64(digest)}"


def verify_password(password: str, stored: str | None) -> bool:
    """Constant-time check; an account without a password (or a malformed hash) never
    matches, after the same amount of work, so timing does not tell which."""
    if stored is None or not stored.startswith("scrypt$"):
        _scrypt(password, b"0" * 16, _SCRYPT_N, _SCRYPT_R, _SCRYPT_P)
        return False
    _, n, r, p, salt, digest = stored.split("$")
    expected = base64.b64decode(digest)
    given = _scrypt(password, base64.b64decode(salt), int(n), int(r), int(p))
    return hmac.compare_digest(given, expected)


def check_password(password: object, field: str = "password") -> str:
    if not isinstance(password, str) or not (
        MIN_PASSWORD_CHARS <= len(password) <= MAX_PASSWORD_CHARS
    ):
        raise InvalidInputError(
            f"{field}: must be {MIN_PASSWORD_CHARS} to {MAX_PASSWORD_CHARS} characters",
            field=field,
        )
    return password


def _scrypt(password: str, salt: bytes, n: int, r: int, p: int) -> bytes:
    return hashlib.scrypt(
        password.encode()[: MAX_PASSWORD_CHARS * 4],
        salt=salt,
        n=n,
        r=r,
        p=p,
        dklen=32,
        maxmem=256 * n * r,
    )


def _b64(raw: bytes) -> str:
    return base64.b64encode(raw).decode()


def digest(secret: str) -> str:
    """The stored form of a token or session id."""
    return hashlib.sha256(secret.encode()).hexdigest()


# the registry --------------------------------------------------------------------------------
class Accounts:
    """Accounts, tokens and sessions over the store (every call is one transaction)."""

    def __init__(self, store: Store) -> None:
        self.store = store

    # accounts ------------------------------------------------------------------------------
    def ensure_bootstrap(self) -> Account:
        """The admin account the bootstrap token (`REPLICA_API_TOKEN` or the generated one)
        authenticates as; created, without a password, on first start."""
        with self.store.transaction() as conn:
            conn.execute(
                "INSERT OR IGNORE INTO accounts (name, role, password_hash, created_at) "
                "VALUES (?, 'admin', NULL, ?)",
                (BOOTSTRAP_ACCOUNT, time.time()),
            )
        return self.get(BOOTSTRAP_ACCOUNT)

    def add(self, name: str, role: Role | str, password: str | None) -> Account:
        check_name(name, "name")
        role = Role.parse(role)
        hashed = None if password is None else hash_password(password)
        try:
            with self.store.transaction() as conn:
                conn.execute(
                    "INSERT INTO accounts (name, role, password_hash, created_at) "
                    "VALUES (?, ?, ?, ?)",
                    (name, role.value, hashed, time.time()),
                )
        except sqlite3.IntegrityError:
            raise ConflictError(
                f"account '{name}' already exists", field="name", code="duplicate"
            ) from None
        return self.get(name)

    def get(self, name: str) -> Account:
        with self.store.read() as conn:
            row = conn.execute("SELECT * FROM accounts WHERE name = ?", (name,)).fetchone()
        if row is None:
            raise NotFoundError(f"account '{name}' does not exist", field="name")
        return _account(row)

    def list(self) -> list[Account]:
        with self.store.read() as conn:
            rows = conn.execute("SELECT * FROM accounts ORDER BY name").fetchall()
        return [_account(r) for r in rows]

    def remove(self, name: str) -> None:
        with self.store.transaction() as conn:
            if conn.execute("DELETE FROM accounts WHERE name = ?", (name,)).rowcount == 0:
                raise NotFoundError(f"account '{name}' does not exist", field="name")

    def set_role(self, name: str, role: Role | str) -> Account:
        role = Role.parse(role)
        with self.store.transaction() as conn:
            cur = conn.execute("UPDATE accounts SET role = ? WHERE name = ?", (role.value, name))
            if cur.rowcount == 0:
                raise NotFoundError(f"account '{name}' does not exist", field="name")
        return self.get(name)

    def set_password(self, name: str, password: str) -> None:
        hashed = hash_password(password)
        with self.store.transaction() as conn:
            cur = conn.execute(
                "UPDATE accounts SET password_hash = ? WHERE name = ?", (hashed, name)
            )
            if cur.rowcount == 0:
                raise NotFoundError(f"account '{name}' does not exist", field="name")

    def check_login(self, name: str, password: str) -> Account | None:
        """The account when `password` is its password, else None (same work either way)."""
        with self.store.read() as conn:
            row = conn.execute("SELECT * FROM accounts WHERE name = ?", (name,)).fetchone()
        ok = verify_password(password, None if row is None else row["password_hash"])
        return _account(row) if ok and row is not None else None

    # API tokens ----------------------------------------------------------------------------
    def create_token(self, account: str, label: str) -> tuple[TokenInfo, str]:
        """A new token for `account`: its record and the token itself (shown once)."""
        secret = "rpl_" + secrets.token_urlsafe(32)
        now = time.time()
        with self.store.transaction() as conn:
            row = conn.execute("SELECT id FROM accounts WHERE name = ?", (account,)).fetchone()
            if row is None:
                raise NotFoundError(f"account '{account}' does not exist", field="account")
            cur = conn.execute(
                "INSERT INTO api_tokens (account_id, digest, label, created_at) "
                "VALUES (?, ?, ?, ?)",
                (row["id"], digest(secret), label, now),
            )
            token_id = int(cur.lastrowid or 0)
        return TokenInfo(token_id, account, label, now, None), secret

    def tokens(self, account: str | None = None) -> list[TokenInfo]:
        sql = (
            "SELECT t.id, a.name AS account, t.label, t.created_at, t.revoked_at "
            "FROM api_tokens t JOIN accounts a ON a.id = t.account_id"
        )
        args: tuple = ()
        if account is not None:
            sql += " WHERE a.name = ?"
            args = (account,)
        with self.store.read() as conn:
            rows = conn.execute(sql + " ORDER BY t.id", args).fetchall()
        return [
            TokenInfo(r["id"], r["account"], r["label"], r["created_at"], r["revoked_at"])
            for r in rows
        ]

    def revoke_token(self, token_id: int, account: str | None = None) -> TokenInfo:
        """Revoke token `token_id` (only among `account`'s when given)."""
        found = [t for t in self.tokens(account) if t.id == token_id]
        if not found:
            raise NotFoundError(f"token {token_id} does not exist", field="id")
        with self.store.transaction() as conn:
            conn.execute(
                "UPDATE api_tokens SET revoked_at = ? WHERE id = ? AND revoked_at IS NULL",
                (time.time(), token_id),
            )
        return next(t for t in self.tokens(found[0].account) if t.id == token_id)

    def token_account(self, secret: str) -> Account | None:
        with self.store.read() as conn:
            row = conn.execute(
                "SELECT a.* FROM api_tokens t JOIN accounts a ON a.id = t.account_id "
                "WHERE t.digest = ? AND t.revoked_at IS NULL",
                (digest(secret),),
            ).fetchone()
        return None if row is None else _account(row)

    # sessions ------------------------------------------------------------------------------
    def open_session(self, account: Account, ttl_s: float) -> tuple[str, float]:
        """A new session id for `account` and its expiry (UNIX time [s])."""
        secret = secrets.token_urlsafe(32)
        now = time.time()
        with self.store.transaction() as conn:
            conn.execute("DELETE FROM sessions WHERE expires_at < ?", (now,))
            conn.execute(
                "INSERT INTO sessions (digest, account_id, created_at, expires_at) "
                "VALUES (?, ?, ?, ?)",
                (digest(secret), account.id, now, now + ttl_s),
            )
        return secret, now + ttl_s

    def session_account(self, secret: str) -> tuple[Account, float] | None:
        with self.store.read() as conn:
            row = conn.execute(
                "SELECT a.*, s.expires_at FROM sessions s JOIN accounts a ON a.id = s.account_id "
                "WHERE s.digest = ? AND s.expires_at > ?",
                (digest(secret), time.time()),
            ).fetchone()
        return None if row is None else (_account(row), float(row["expires_at"]))

    def close_session(self, secret: str) -> None:
        with self.store.transaction() as conn:
            conn.execute("DELETE FROM sessions WHERE digest = ?", (digest(secret),))


def _account(row: sqlite3.Row) -> Account:
    return Account(
        id=int(row["id"]),
        name=row["name"],
        role=Role(row["role"]),
        has_password=row["password_hash"] is not None,
        created_at=float(row["created_at"]),
    )


__all__ = [
    "BOOTSTRAP_ACCOUNT",
    "Account",
    "Accounts",
    "Role",
    "TokenInfo",
    "check_password",
    "digest",
    "hash_password",
    "verify_password",
]
