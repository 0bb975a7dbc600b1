"""Fitted maps: fit (off the event loop), store, mark stale, refit, evaluate.

A map is fitted from the keypoints two workspaces share by name (sorted by name, so the
fit never depends on list order) and remembers both workspaces' revisions; when either
changes, the map reads `stale: true` until refitted. Fitted maps are cached in memory, so
evaluation never touches the database after the first call.
"""

from __future__ import annotations

import json
import logging
import math
import sqlite3
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from server.errors import ConflictError, FitError, InvalidInputError, NotFoundError
from server.records import Evaluation, MapRecord, Workspace
from server.services.workspaces import WorkspaceService
from server.store import Store
from server.validation import check_name
from sim.config import DEFAULT_BOX_HI_M, DEFAULT_BOX_LO_M

log = logging.getLogger(__name__)

MAX_BATCH = 10_000
# Used only if the mapping package does not publish its own minimum per method.
_FALLBACK_MIN_KEYPOINTS = {"kabsch": 3, "affine": 4, "tps": 4}


@dataclass(frozen=True)
class MapServiceConfig:
    """default_method: used when a fit names none. box_lo_m/box_hi_m (3,): the follower
    workspace box the quality is computed over [m]. fit_workers: fits run at once.
    fit_in_process: fit in worker processes (server.fit_pool), not in the API's process."""

    default_method: str = "auto"
    box_lo_m: tuple[float, float, float] = DEFAULT_BOX_LO_M
    box_hi_m: tuple[float, float, float] = DEFAULT_BOX_HI_M
    quality_spacing_m: float = 0.02
    fit_workers: int = 1
    fit_in_process: bool = True


def methods() -> tuple[str, ...]:
    import mapping

    return tuple(getattr(mapping, "METHODS", ("diff", "rdiff", "tadiff")))


def min_keypoints(method: str) -> int:
    """Fewest keypoints `method` fits from: `mapping.min_keypoints` if published, else the
    method module's `MIN_KEYPOINTS` (mapping's own convention), else a fallback table."""
    import importlib

    import mapping

    public = getattr(mapping, "min_keypoints", None)
    if callable(public):
        return int(public(method))
    fitters = getattr(getattr(mapping, "api", None), "_FITTERS", {})
    target = fitters.get(method)
    if isinstance(target, str):
        try:
            module = importlib.import_module(target.split(":")[0])
        except ImportError:
            module = None
        if module is not None and hasattr(module, "MIN_KEYPOINTS"):
            return int(module.MIN_KEYPOINTS)
    return _FALLBACK_MIN_KEYPOINTS.get(method, 1)


class MapService:
    """Fit, list, get, refit, delete and evaluate maps."""

    def __init__(
        self,
        store: Store,
        workspaces: WorkspaceService,
        config: MapServiceConfig | None = None,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self._store = store
        self._workspaces = workspaces
        self.config = config or MapServiceConfig()
        self._clock = clock
        self._fit_slots = threading.BoundedSemaphore(max(1, self.config.fit_workers))
        self._cache: dict[int, tuple[float, Any]] = {}
        self._cache_lock = threading.Lock()

    # fitting -----------------------------------------------------------------------------
    def create(
        self,
        primary: str,
        follower: str,
        method: str | None = None,
        options: Mapping[str, Any] | None = None,
    ) -> MapRecord:
        """Fit a map from `primary`'s to `follower`'s workspace and store it. Blocking: call
        it from a worker thread. Raises InvalidInputError, NotFoundError, ConflictError (too few
        shared keypoints) or FitError (the fit itself failed; the message says why)."""
        method = self._check_request(primary, follower, method, options)
        options = dict(options or {})
        with self._store.read() as conn:
            pw = self._workspaces.get_in(conn, primary)
            fw = self._workspaces.get_in(conn, follower)
        fitted = self._fit(pw, fw, method, options)
        now = self._clock()
        with self._store.transaction() as conn:
            cur = conn.execute(
                "INSERT INTO maps (primary_ws, follower_ws, method, options, keypoints,"
                " primary_revision, follower_revision, params, report, quality, created_at,"
                " updated_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (primary, follower, method, *fitted.columns(), now, now),
            )
            map_id = int(cur.lastrowid)
            record = _load(conn, map_id)
        self._remember(map_id, record.updated_at, fitted.map)
        return record

    def refit(self, map_id: int) -> MapRecord:
        """Fit again from the workspaces' current keypoints, same method and options."""
        old = self.get(map_id)
        with self._store.read() as conn:
            pw = self._workspaces.get_in(conn, old.primary)
            fw = self._workspaces.get_in(conn, old.follower)
        fitted = self._fit(pw, fw, old.method, dict(old.options))
        now = self._clock()
        with self._store.transaction() as conn:
            cur = conn.execute(
                "UPDATE maps SET keypoints = ?, primary_revision = ?, follower_revision = ?,"
                " params = ?, report = ?, quality = ?, updated_at = ? WHERE id = ?",
                (*fitted.columns()[1:], now, map_id),
            )
            if cur.rowcount == 0:
                raise NotFoundError(f"map {map_id} does not exist", field="id")
            record = _load(conn, map_id)
        self._remember(map_id, record.updated_at, fitted.map)
        return record

    # reads -------------------------------------------------------------------------------
    def list(
        self, primary: str | None = None, follower: str | None = None
    ) -> tuple[MapRecord, ...]:
        where, args = [], []
        if primary is not None:
            where.append("m.primary_ws = ?")
            args.append(primary)
        if follower is not None:
            where.append("m.follower_ws = ?")
            args.append(follower)
        sql = _SELECT + (" WHERE " + " AND ".join(where) if where else "") + " ORDER BY m.id"
        with self._store.read() as conn:
            return tuple(_record(r) for r in conn.execute(sql, args))

    def get(self, map_id: int) -> MapRecord:
        with self._store.read() as conn:
            record = _load(conn, map_id)
        if record is None:
            raise NotFoundError(f"map {map_id} does not exist", field="id")
        return record

    def delete(self, map_id: int) -> None:
        with self._store.transaction() as conn:
            if _load(conn, map_id) is None:
                raise NotFoundError(f"map {map_id} does not exist", field="id")
            robot = conn.execute(
                "SELECT robot FROM assignments WHERE map_id = ?", (map_id,)
            ).fetchone()
            if robot is not None:
                raise ConflictError(
                    f"map {map_id} drives follower '{robot['robot']}': assign another map "
                    "(or none) to it first",
                    field="id",
                    code="in_use",
                )
            conn.execute("DELETE FROM maps WHERE id = ?", (map_id,))
        with self._cache_lock:
            self._cache.pop(map_id, None)

    def get_map(self, map_id: int) -> Any:
        """The fitted `mapping.Map` (cached; reloaded from the database once per change)."""
        with self._cache_lock:
            cached = self._cache.get(map_id)
        if cached is not None:
            return cached[1]
        import mapping

        with self._store.read() as conn:
            row = conn.execute(
                "SELECT params, updated_at FROM maps WHERE id = ?", (map_id,)
            ).fetchone()
        if row is None:
            raise NotFoundError(f"map {map_id} does not exist", field="id")
        fitted = mapping.from_dict(json.loads(row["params"]))
        self._remember(map_id, row["updated_at"], fitted)
        return fitted

    def cached_map(self, map_id: int) -> Any | None:
        """The fitted map if it is in memory, else None (never blocks on the database)."""
        with self._cache_lock:
            cached = self._cache.get(map_id)
        return None if cached is None else cached[1]

    # evaluation --------------------------------------------------------------------------
    def evaluate(
        self,
        map_id: int,
        positions: np.ndarray,
        wxyz: np.ndarray | None = None,
        velocities: np.ndarray | None = None,
        jacobian: bool = False,
        fitted: Any = None,
    ) -> Evaluation:
        """Map N poses. positions (N, 3) [m], wxyz (N, 4) or None, velocities (N, 3) [m/s] or
        None; inputs already checked (finite, right shapes, unit quaternions)."""
        m = fitted if fitted is not None else self.get_map(map_id)
        n = positions.shape[0]
        if n > MAX_BATCH:
            raise InvalidInputError(f"poses: at most {MAX_BATCH} poses per call", field="poses")
        from mapping import MappingError

        try:
            if n == 1:
                pos = m.position(positions[0])[None, :]
                quat = None if wxyz is None else m.orientation(positions[0], wxyz[0])[None, :]
                vel = None if velocities is None else m.velocity(positions[0], velocities[0])[None]
                jac = m.jacobian(positions[0])[None] if jacobian else None
            else:
                pos = m.position(positions)
                quat = None if wxyz is None else m.orientation(positions, wxyz)
                vel = None if velocities is None else m.velocity(positions, velocities)
                jac = m.jacobian(positions) if jacobian else None
        except MappingError as exc:
            raise InvalidInputError(f"poses: {exc}", field="poses") from None
        for name, arr in (("position", pos), ("wxyz", quat), ("velocity", vel), ("jacobian", jac)):
            if arr is not None and not np.all(np.isfinite(arr)):
                raise InvalidInputError(
                    f"{name}: the map gives no finite value here (input too far out)",
                    field="position",
                )
        return Evaluation(position=pos, wxyz=quat, velocity=vel, jacobian=jac)

    # internals ---------------------------------------------------------------------------
    def _check_request(
        self,
        primary: str,
        follower: str,
        method: str | None,
        options: Mapping[str, Any] | None,
    ) -> str:
        check_name(primary, "primary")
        check_name(follower, "follower")
        if primary == follower:
            raise InvalidInputError(
                "follower: must differ from primary (a map links two workspaces)", field="follower"
            )
        method = self.config.default_method if method is None else method
        known = methods()
        if method not in known:
            raise InvalidInputError(
                f"method: unknown method {method!r}; one of {list(known)}", field="method"
            )
        if options is not None and not isinstance(options, Mapping):
            raise InvalidInputError("options: must be an object", field="options")
        try:
            json.dumps(dict(options or {}), allow_nan=False)
        except (TypeError, ValueError):
            raise InvalidInputError(
                "options: must be JSON values (no NaN or inf)", field="options"
            ) from None
        return method

    def _fit(self, pw: Workspace, fw: Workspace, method: str, options: dict[str, Any]) -> _Fitted:
        need = min_keypoints(method)
        for role, ws in (("primary", pw), ("follower", fw)):
            if len(ws.keypoints) < need:
                raise InvalidInputError(
                    f"{role}: workspace '{ws.name}' has {len(ws.keypoints)} keypoints; "
                    f"method {method!r} needs at least {need}",
                    field=role,
                    code="too_few_keypoints",
                )
        names = sorted(set(pw.keypoint_names) & set(fw.keypoint_names))
        if len(names) < max(need, 1):
            raise ConflictError(
                f"workspaces '{pw.name}' and '{fw.name}' share {len(names)} keypoint names "
                f"({names}); method {method!r} needs at least {need}. Keypoints correspond "
                "by name: give them the same names.",
                field="follower",
                code="too_few_shared_keypoints",
            )
        pk = {k.name: k for k in pw.keypoints}
        fk = {k.name: k for k in fw.keypoints}
        src = np.array([pk[n].position for n in names], dtype=float)
        dst = np.array([fk[n].position for n in names], dtype=float)
        orient = all(pk[n].wxyz is not None and fk[n].wxyz is not None for n in names)
        src_q = np.array([pk[n].wxyz for n in names], dtype=float) if orient else None
        dst_q = np.array([fk[n].wxyz for n in names], dtype=float) if orient else None
        import mapping

        lo, hi = np.asarray(self.config.box_lo_m), np.asarray(self.config.box_hi_m)
        spacing = self.config.quality_spacing_m
        with self._fit_slots:
            try:
                if self.config.fit_in_process:
                    from server.fit_pool import fit_in_worker

                    args = (method, src, dst, src_q, dst_q, options, lo, hi, spacing)
                    fitted, quality = fit_in_worker(self.config.fit_workers, *args)
                else:
                    fitted = mapping.fit(
                        method, src, dst, src_wxyz=src_q, dst_wxyz=dst_q, **options
                    )
                    quality = mapping.quality(fitted, lo, hi, spacing=spacing)
            except FitError:
                raise
            except (mapping.MappingError, TypeError) as exc:
                field = _option_field(str(exc), options)
                raise FitError(f"fit failed ({method}): {exc}", field=field) from None
            except Exception as exc:  # a bug in a method must read as a failed fit, not a 500
                log.exception("fit with method %r raised", method)
                raise FitError(f"fit failed ({method}): {type(exc).__name__}: {exc}") from None
        return _Fitted(
            map=fitted,
            names=tuple(names),
            orientation=orient,
            primary_revision=pw.revision,
            follower_revision=fw.revision,
            options=options,
            quality=quality,
        )

    def _remember(self, map_id: int, version: float, fitted: Any) -> None:
        with self._cache_lock:
            self._cache[map_id] = (version, fitted)


@dataclass(frozen=True)
class _Fitted:
    map: Any
    names: tuple[str, ...]
    orientation: bool
    primary_revision: int
    follower_revision: int
    options: dict[str, Any]
    quality: Any

    def columns(self) -> tuple[Any, ...]:
        """(options, keypoints, primary_revision, follower_revision, params, report, quality)."""
        report = _jsonable(self.map.report)
        report["orientation"] = self.orientation
        return (
            json.dumps(self.options),
            json.dumps(list(self.names)),
            self.primary_revision,
            self.follower_revision,
            json.dumps(_jsonable(self.map.to_dict())),
            json.dumps(report),
            json.dumps(_jsonable(self.quality)),
        )


def _option_field(message: str, options: Mapping[str, Any]) -> str | None:
    for key in options:
        if str(key) in message:
            return f"options.{key}"
    return "options" if "option" in message else None


def _jsonable(value: Any) -> Any:
    """Dataclasses, numpy values and nested containers -> JSON (non-finite floats: None)."""
    if hasattr(value, "to_dict") and callable(value.to_dict) and not isinstance(value, dict):
        return _jsonable(value.to_dict())
    if hasattr(value, "__dataclass_fields__"):
        return {k: _jsonable(getattr(value, k)) for k in value.__dataclass_fields__}
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return _jsonable(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if value is None or isinstance(value, bool | int | float | str):
        return value
    return str(value)


_SELECT = (
    "SELECT m.*, pw.revision AS p_rev, fw.revision AS f_rev FROM maps m"
    " LEFT JOIN workspaces pw ON pw.name = m.primary_ws"
    " LEFT JOIN workspaces fw ON fw.name = m.follower_ws"
)


def _load(conn: sqlite3.Connection, map_id: int) -> MapRecord | None:
    row = conn.execute(_SELECT + " WHERE m.id = ?", (map_id,)).fetchone()
    return None if row is None else _record(row)


def _record(row: sqlite3.Row) -> MapRecord:
    report = json.loads(row["report"])
    return MapRecord(
        id=row["id"],
        primary=row["primary_ws"],
        follower=row["follower_ws"],
        method=row["method"],
        options=json.loads(row["options"]),
        keypoints=tuple(json.loads(row["keypoints"])),
        orientation=bool(report.get("orientation", False)),
        report=report,
        quality=json.loads(row["quality"]),
        stale=row["p_rev"] != row["primary_revision"] or row["f_rev"] != row["follower_revision"],
        primary_revision=row["primary_revision"],
        follower_revision=row["follower_revision"],
        created_at=row["created_at"],
        updated_at=row["updated_at"],
    )
