"""The security parts of a running server, built by `create_app`: accounts, the
authenticator, the login limiter and the audit log (`app.state.security`)."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

from server.accounts import Accounts
from server.audit import AuditAction, AuditLog
from server.auth import Authenticator, LoginLimiter, Principal
from server.settings import Settings
from server.store import Store


@dataclass
class Security:
    accounts: Accounts
    auth: Authenticator
    audit: AuditLog
    limiter: LoginLimiter
    settings: Settings
    # Who set the primary target last: (account, via, client); a change is audited.
    _target_source: tuple[str, str, str] | None = None
    _lock: threading.Lock = field(default_factory=threading.Lock)

    @classmethod
    def build(cls, settings: Settings, store: Store, bootstrap_token: str) -> Security:
        accounts = Accounts(store)
        return cls(
            accounts=accounts,
            auth=Authenticator(accounts, bootstrap_token),
            audit=AuditLog(store),
            limiter=LoginLimiter(settings.login_max_failures, settings.login_window_s),
            settings=settings,
        )

    def open(self) -> None:
        """After the store opened: the bootstrap admin account, the audit writer."""
        self.accounts.ensure_bootstrap()
        self.audit.start()

    def close(self) -> None:
        """Before the store closes: every queued audit entry is written."""
        self.audit.stop()

    def record(
        self,
        who: Principal,
        client: str,
        action: AuditAction,
        detail: str = "",
        outcome: str = "ok",
    ) -> None:
        self.audit.record(who.name, who.role, who.via, client, action, detail, outcome)

    def target_source_changed(self, who: Principal, client: str, channel: str) -> str | None:
        """When the primary target now comes from a different source than the last time,
        the previous source (as text, "" for none); else None."""
        source = (who.name, channel, client)
        with self._lock:
            before, self._target_source = self._target_source, source
        if before == source:
            return None
        return "" if before is None else f"{before[0]} via {before[1]} from {before[2]}"


__all__ = ["Security"]
