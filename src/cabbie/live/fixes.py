"""A batch of fleet fixes as the live service reads it: JSON, Arrow IPC or Parquet -> arrays.

Every format carries the same five fields per fix: ``vehicle`` (text or integer id), ``time``
(epoch seconds, UTC, as a number; or an ISO-8601 text or a zone-aware timestamp column),
``lon``, ``lat`` (WGS 84 degrees) and ``occupied`` (carrying a passenger; optional, null where
unknown). A value that cannot be read (a missing vehicle, a time that is no time, a text where a
number belongs) does not fail the batch: it becomes NaN or an empty vehicle, which the ingest's
row checks reject as ``unparseable`` / ``invalid_time``, counted like every other reject.

The journal (:mod:`cabbie.live.journal`) stores a batch as Arrow IPC in :func:`to_arrow`'s
columns, so what is replayed after a restart is bit for bit what was applied.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from datetime import datetime
from typing import Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.ipc as ipc
import pyarrow.parquet as pq

from cabbie.errors import CabbieError, shorten

#: The columns of a batch (journal and Arrow/Parquet bodies).
COLUMNS = ("vehicle", "time", "lon", "lat", "occupied")
#: A vehicle id longer than this is cut (names are for people, not payloads).
MAX_VEHICLE = 100


class BatchError(CabbieError):
    """A batch body that is not a batch at all (not Arrow, no ``lon`` column, ...): 400."""


@dataclass(frozen=True)
class FixBatch:
    """One batch's fixes as arrays, in the order they were sent."""

    vehicle: npt.NDArray[np.object_]  # str ("" where missing)
    t: npt.NDArray[np.float64]  # UTC epoch seconds (NaN: missing or unreadable)
    lon: npt.NDArray[np.float64]
    lat: npt.NDArray[np.float64]
    occupied: npt.NDArray[np.int8]  # 1, 0, -1 unknown

    def __len__(self) -> int:
        return len(self.t)

    def to_arrow(self) -> pa.Table:
        """Return the batch as an Arrow table of :data:`COLUMNS` (the journal's)."""
        occ = self.occupied
        return pa.table(
            {
                "vehicle": pa.array(self.vehicle.tolist(), pa.string()),
                "time": pa.array(self.t, pa.float64()),
                "lon": pa.array(self.lon, pa.float64()),
                "lat": pa.array(self.lat, pa.float64()),
                "occupied": pa.array(occ == 1, mask=occ < 0),
            }
        )


def empty_batch() -> FixBatch:
    z = np.zeros(0)
    return FixBatch(np.zeros(0, object), z, z, z, np.zeros(0, np.int8))


def _number(v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return math.nan
    return float(v)


def _time(v: Any) -> float:
    """Return a JSON time (epoch seconds, milliseconds past 1e11, or ISO-8601 with a zone) as
    UTC epoch seconds; NaN if it is none (a naive text has no zone: refused, not guessed)."""
    if isinstance(v, str):
        try:
            when = datetime.fromisoformat(v.strip().replace("Z", "+00:00"))
        except ValueError:
            return math.nan
        return when.timestamp() if when.tzinfo else math.nan
    x = _number(v)
    return x / 1000.0 if abs(x) > 1e11 else x


def _vehicle(v: Any) -> str:
    if isinstance(v, bool) or v is None:
        return ""
    if isinstance(v, int | str):
        return str(v)[:MAX_VEHICLE]
    return ""


def _occupied(v: Any) -> int:
    if isinstance(v, bool):
        return int(v)
    if isinstance(v, int) and v in (0, 1):
        return v
    return -1


def from_json(fixes: list[dict[str, Any]]) -> FixBatch:
    """Return the batch of a JSON list of fix objects (values already type-checked loosely)."""
    return FixBatch(
        np.array([_vehicle(f.get("vehicle")) for f in fixes], dtype=object),
        np.array([_time(f.get("time")) for f in fixes], dtype=np.float64),
        np.array([_number(f.get("lon")) for f in fixes], dtype=np.float64),
        np.array([_number(f.get("lat")) for f in fixes], dtype=np.float64),
        np.array([_occupied(f.get("occupied")) for f in fixes], dtype=np.int8),
    )


def from_table(table: pa.Table, what: str = "body") -> FixBatch:
    """Return the batch of an Arrow table with :data:`COLUMNS` (``occupied`` optional);
    BatchError naming a missing column or one of an unusable type."""
    missing = [c for c in COLUMNS[:4] if c not in table.column_names]
    if missing:
        raise BatchError(f"{what}: no column {', '.join(missing)} (need {', '.join(COLUMNS)})")
    n = table.num_rows

    def floats(name: str) -> npt.NDArray[np.float64]:
        col = table.column(name)
        if not (pa.types.is_integer(col.type) or pa.types.is_floating(col.type)):
            raise BatchError(f"{what}: column {name} is {col.type}, not a number")
        return np.asarray(pc.fill_null(col.cast(pa.float64()), math.nan), dtype=np.float64)

    tcol = table.column("time")
    if pa.types.is_timestamp(tcol.type):
        if tcol.type.tz is None:
            raise BatchError(f"{what}: column time is a timestamp without a zone; give UTC")
        us = pc.cast(tcol, pa.timestamp("us", "UTC")).cast(pa.int64())
        t = np.asarray(pc.fill_null(us.cast(pa.float64()), math.nan)) / 1e6
    else:
        t = floats("time")
        t = np.where(np.abs(t) > 1e11, t / 1000.0, t)
    veh = table.column("vehicle")
    if not (pa.types.is_integer(veh.type) or pa.types.is_string(veh.type)):
        raise BatchError(f"{what}: column vehicle is {veh.type}, not text or an integer")
    names = [("" if v is None else str(v)[:MAX_VEHICLE]) for v in veh.to_pylist()]
    occ = np.full(n, -1, np.int8)
    if "occupied" in table.column_names:
        col = table.column("occupied")
        if not pa.types.is_boolean(col.type):
            raise BatchError(f"{what}: column occupied is {col.type}, not a boolean")
        valid = np.asarray(pc.is_valid(col))
        occ[valid] = np.asarray(pc.fill_null(col, False))[valid].astype(np.int8)
    return FixBatch(np.array(names, dtype=object), t, floats("lon"), floats("lat"), occ)


def from_arrow_ipc(body: bytes, what: str = "body") -> FixBatch:
    """Return the batch of an Arrow IPC stream or file; BatchError if it is neither."""
    try:
        return from_table(ipc.open_stream(pa.py_buffer(body)).read_all(), what)
    except pa.ArrowInvalid:
        pass
    try:
        return from_table(ipc.open_file(pa.py_buffer(body)).read_all(), what)
    except pa.ArrowInvalid as exc:
        raise BatchError(f"{what}: not an Arrow IPC stream or file ({shorten(str(exc))})") from None


def from_parquet(body: bytes, what: str = "body") -> FixBatch:
    """Return the batch of a Parquet file's bytes; BatchError if it is not one."""
    try:
        table = pq.read_table(io.BytesIO(body))
    except (pa.ArrowInvalid, OSError) as exc:
        raise BatchError(f"{what}: not a Parquet file ({shorten(str(exc))})") from None
    return from_table(table, what)


def arrow_ipc(batch: FixBatch) -> bytes:
    """Return the batch as an Arrow IPC stream (what ``cabbie replay`` posts)."""
    sink = pa.BufferOutputStream()
    table = batch.to_arrow()
    with ipc.new_stream(sink, table.schema) as w:
        w.write_table(table)
    return bytes(sink.getvalue())


__all__ = [
    "COLUMNS",
    "BatchError",
    "FixBatch",
    "arrow_ipc",
    "empty_batch",
    "from_arrow_ipc",
    "from_json",
    "from_parquet",
    "from_table",
]
