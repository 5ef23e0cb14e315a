"""Hypothesis strategies from the service's OpenAPI schema: the JSON Schema subset pydantic
writes for its request models (objects, arrays, strings with formats and lengths, bounded
numbers, booleans, null, anyOf, enum/const; ``$ref`` into ``components/schemas``).

Written here because hypothesis-jsonschema 0.23 does not run on this hypothesis (it calls an
internal that is gone) and schemathesis would pull a second HTTP stack into the dev extra.
"""

from __future__ import annotations

from datetime import UTC, datetime, timedelta, timezone
from typing import Any

from hypothesis import strategies as st

DATETIMES = st.datetimes(
    min_value=datetime(1, 1, 2), max_value=datetime(9999, 12, 30)
) | st.datetimes(datetime(2026, 3, 2), datetime(2026, 3, 31))
ZONES = st.sampled_from([None, UTC, *(timedelta(hours=h) for h in (-12, -5, 8, 14))])


def resolve(spec: dict[str, Any], node: Any) -> Any:
    """Return ``node`` with every ``$ref`` into ``components/schemas`` replaced by its schema."""
    if isinstance(node, dict):
        if "$ref" in node:
            name = node["$ref"].rsplit("/", 1)[1]
            return resolve(spec, spec["components"]["schemas"][name])
        return {k: resolve(spec, v) for k, v in node.items()}
    if isinstance(node, list):
        return [resolve(spec, v) for v in node]
    return node


def _iso(dt: datetime, tz: Any) -> str:
    if tz is None:
        return dt.isoformat()
    zone = tz if tz is UTC else timezone(tz)
    return dt.replace(tzinfo=zone).isoformat()


def from_schema(s: dict[str, Any], max_items: int = 5) -> st.SearchStrategy[Any]:
    """Return a strategy of values valid under the (resolved) JSON Schema ``s``."""
    if "const" in s:
        return st.just(s["const"])
    if "enum" in s:
        return st.sampled_from(s["enum"])
    if "anyOf" in s:
        return st.one_of(*(from_schema(x, max_items) for x in s["anyOf"]))
    kind = s.get("type")
    if kind == "object":
        props = s.get("properties", {})
        required = set(s.get("required", []))
        return st.fixed_dictionaries(
            {k: from_schema(v, max_items) for k, v in props.items() if k in required},
            optional={k: from_schema(v, max_items) for k, v in props.items() if k not in required},
        )
    if kind == "array":
        lo = s.get("minItems", 0)
        return st.lists(
            from_schema(s.get("items", {}), max_items),
            min_size=lo,
            max_size=max(lo, min(s.get("maxItems", max_items), max_items)),
        )
    if kind == "string":
        if s.get("format") == "date-time":
            return st.builds(_iso, DATETIMES, ZONES)
        return st.text(min_size=s.get("minLength", 0), max_size=min(s.get("maxLength", 30), 30))
    if kind in ("number", "integer"):
        lo, hi = s.get("minimum"), s.get("maximum")
        if kind == "integer":
            return st.integers(lo, hi)
        return st.floats(lo, hi, allow_nan=False, allow_infinity=False)
    if kind == "boolean":
        return st.booleans()
    if kind == "null":
        return st.none()
    return st.none() | st.booleans() | st.integers() | st.text(max_size=10)
