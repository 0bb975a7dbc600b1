"""The fuzz harness's side of the schema's `x-replica-*` rules (docs/api.md, "Rules JSON
Schema cannot state"): the rules the OpenAPI document declares beyond JSON Schema.

A generator that reads only JSON Schema makes "schema-valid" bodies that break a declared rule
(a random 4-vector is almost never a unit quaternion), which the server rightly refuses. Before
a positive case is sent, `before_call` projects its body onto every rule its body schema
declares, so "positive" means what the whole document says. The projection is keyed only on
the extension keywords, never on a route or a field name: a new body with `x-replica-unit-norm`
is honoured with no change here. Negative cases are sent as generated.

Loaded by schemathesis as a hooks module (`SCHEMATHESIS_HOOKS=tests.server.schema_rules`) or
by importing it (the pytest fuzz tests).
"""

from __future__ import annotations

import math
import os
from functools import cache
from typing import Any

import numpy as np
import requests
import schemathesis

from server.schemas import (
    DISTINCT,
    EQUALS_PATH,
    IN_BOX,
    OPTIONS_OF,
    PRINCIPAL_POINT,
    RIGID,
    SAME_PRESENCE,
    UNIT_NORM,
)

__all__ = ["before_call", "project"]

_JSON_TYPES = {
    "object": dict,
    "array": list,
    "string": str,
    "boolean": bool,
    "null": type(None),
}


def _resolve(schema: Any, root: dict[str, Any]) -> Any:
    while isinstance(schema, dict) and "$ref" in schema:
        node: Any = root
        for part in schema["$ref"].removeprefix("#/").split("/"):
            node = node[part]
        schema = node
    return schema


def _is_type(value: Any, name: str) -> bool:
    if name in ("number", "integer"):
        return isinstance(value, int | float) and not isinstance(value, bool)
    return isinstance(value, _JSON_TYPES.get(name, object))


def _fits(schema: dict[str, Any], value: Any) -> bool:
    """A cheap structural test for picking the anyOf / oneOf branch a value belongs to."""
    kind = schema.get("type")
    if kind is not None and not any(_is_type(value, k) for k in np.atleast_1d(kind)):
        return False
    if isinstance(value, dict):
        if any(k not in value for k in schema.get("required", ())):
            return False
        if schema.get("additionalProperties") is False:
            return set(value) <= set(schema.get("properties", {}))
    if isinstance(value, list) and "prefixItems" in schema:
        return len(value) == len(schema["prefixItems"])
    return True


def _unit_norm(value: Any) -> Any:
    norm = math.sqrt(sum(float(v) ** 2 for v in value))
    if norm < 1e-6:
        return [1.0, 0.0, 0.0, 0.0]
    return [float(v) / norm for v in value]


def _rigid(value: Any) -> Any:
    rows = [list(r) for r in value]
    R = np.array([r[:3] for r in rows[:3]], dtype=float)
    U, _, Vt = np.linalg.svd(R)
    if np.linalg.det(U @ Vt) < 0:
        U[:, -1] *= -1
    R = np.clip(U @ Vt, -1.0, 1.0)
    for i in range(3):
        rows[i][:3] = [float(x) for x in R[i]]
    return rows


def _inside(v: float, size: float) -> float:
    return float(v) if 0 < v < size else size / 2.0


def _principal_point(names: dict[str, str], body: dict[str, Any]) -> None:
    K, w, h = body.get(names["K"]), body.get(names["width"]), body.get(names["height"])
    if not isinstance(K, list) or not _is_type(w, "number") or not _is_type(h, "number"):
        return
    if len(K) == 3 and all(isinstance(r, list) and len(r) == 3 for r in K):
        K[0][2], K[1][2] = _inside(K[0][2], w), _inside(K[1][2], h)
    elif len(K) == 9:
        K[2], K[5] = _inside(K[2], w), _inside(K[5], h)


def _distinct(names: list[str], body: dict[str, Any]) -> None:
    seen: set[Any] = set()
    for name in names:
        v = body.get(name)
        if isinstance(v, str) and v in seen:
            # Change the last character: the name pattern allows any letter or digit there.
            body[name] = v[:-1] + ("a" if v[-1] != "a" else "b")
        seen.add(body.get(name))


def _same_presence(names: list[str], items: list[Any]) -> None:
    for name in names:
        given = [isinstance(it, dict) and it.get(name) is not None for it in items]
        if any(given) and not all(given):
            for it in items:
                if isinstance(it, dict):
                    it.pop(name, None)


@cache
def _arms(base_url: str) -> dict[str, dict[str, Any]]:
    """Each role's arm, as GET /api/v1/cell answers (the rule's own source: box and reach).
    The credentials are the run's: REPLICA_FUZZ_AUTHORIZATION, the Authorization value."""
    origin = base_url.split("/api/")[0].rstrip("/")
    auth = os.environ.get("REPLICA_FUZZ_AUTHORIZATION", "")
    cell = requests.get(f"{origin}/api/v1/cell", headers={"Authorization": auth}, timeout=30)
    cell.raise_for_status()
    return {a["role"]: a for a in cell.json()["arms"]}


def _in_box(value: list[Any], arm: dict[str, Any]) -> list[float]:
    """Into the box, then towards the shoulder until even a flange pointing straight away
    from it is within reach (|flange - shoulder| <= |p - shoulder| + flange_behind_tcp_m)."""
    lo, hi = (np.asarray(arm["box"][k], dtype=float) for k in ("lo", "hi"))
    p = np.clip(np.asarray(value, dtype=float), lo, hi)
    reach = arm["reach"]
    shoulder = np.asarray(reach["shoulder"], dtype=float)
    room = reach["reach_m"] - reach["flange_behind_tcp_m"] - 1e-3
    d = float(np.linalg.norm(p - shoulder))
    if d > room > 0:
        p = shoulder + (p - shoulder) * (room / d)
    if np.any(p < lo) or np.any(p > hi):
        p = np.clip(p, lo, hi)  # a box mostly out of reach: the nearest box point
    return [float(v) for v in p]


def project(
    schema: Any, value: Any, root: dict[str, Any], path: dict[str, Any], base_url: str = ""
) -> Any:
    """`value` moved onto every `x-replica-*` rule `schema` (and its parts) declares."""
    schema = _resolve(schema, root)
    if not isinstance(schema, dict):
        return value
    for key in ("anyOf", "oneOf"):
        for branch in schema.get(key, ()):
            branch = _resolve(branch, root)
            if _fits(branch, value):
                value = project(branch, value, root, path, base_url)
                break
    for branch in schema.get("allOf", ()):
        value = project(branch, value, root, path, base_url)
    if EQUALS_PATH in schema and value is not None and schema[EQUALS_PATH] in path:
        value = path[schema[EQUALS_PATH]]
    if OPTIONS_OF in schema and isinstance(value, dict):
        # Each method has its own keyword options (docs/api.md); none is always valid.
        value = {}
    if UNIT_NORM in schema and isinstance(value, list) and value:
        value = _unit_norm(value)
    if RIGID in schema and isinstance(value, list) and len(value) == 4:
        value = _rigid(value)
    if IN_BOX in schema and isinstance(value, list) and len(value) == 3 and base_url:
        arm = _arms(base_url).get(schema[IN_BOX])
        if arm is not None:
            value = _in_box(value, arm)
    if SAME_PRESENCE in schema and isinstance(value, list):
        _same_presence(schema[SAME_PRESENCE], value)
    if isinstance(value, dict):
        props = schema.get("properties", {})
        for k in list(value):
            if k in props:
                value[k] = project(props[k], value[k], root, path, base_url)
        if PRINCIPAL_POINT in schema:
            _principal_point(schema[PRINCIPAL_POINT], value)
        if DISTINCT in schema:
            _distinct(schema[DISTINCT], value)
    elif isinstance(value, list):
        prefix = schema.get("prefixItems")
        for i, item in enumerate(value):
            sub = prefix[i] if prefix and i < len(prefix) else schema.get("items")
            if sub is not None:
                value[i] = project(sub, item, root, path, base_url)
    return value


def _body_schema(case: Any) -> Any:
    for body in case.operation.body:
        if body.media_type == case.media_type:
            return body.definition.get("schema")
    return None


def before_call(ctx: Any, case: Any, kwargs: dict[str, Any]) -> None:
    meta = case.meta
    if meta is None or not meta.generation.mode.is_positive:
        return
    if not isinstance(case.body, dict | list):
        return
    schema = _body_schema(case)
    if schema is None:
        return
    # schemathesis bundles a body's schema: its refs point into its own `x-bundled`.
    root = {**case.operation.schema.raw_schema, "x-bundled": schema.get("x-bundled", {})}
    base_url = case.operation.schema.get_base_url()
    path = dict(case.path_parameters or {})
    case.body = project(schema, case.body, root, path, base_url)


# A global hook: registered only when schemathesis loads this module as its hooks module, so
# importing `project` (tests/server/test_schema_rules.py) leaves the in-process fuzz alone.
if os.environ.get("SCHEMATHESIS_HOOKS") == __name__:
    schemathesis.hook(before_call)
