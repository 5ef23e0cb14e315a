"""The Arrow tables of one batch: points, rejects, trips and moves (schemas in :mod:`schema`).

Times are stored as UTC milliseconds; a trip's or move's ``day`` and ``slot`` are the local date
and slot (:func:`cabbie.maps.slot_of`) of the time it started or entered its cell.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc

from cabbie.ingest import schema
from cabbie.ingest.config import IngestConfig
from cabbie.ingest.matching import Moves, Visits
from cabbie.maps import slot_of
from cabbie.timezone import utc_offsets

_DAY_S = 86400
IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


def day_slot(t_utc: FloatArray, cfg: IngestConfig) -> tuple[pa.Array, pa.Array]:
    """Return the local date (date32) and the slot (int16) of each UTC epoch second."""
    local = t_utc + utc_offsets(t_utc, cfg.tz)
    day = np.floor(local / _DAY_S)
    slot = slot_of(
        local - day * _DAY_S, first_s=cfg.first_slot_s, slot_s=cfg.slot_s, n_slots=cfg.n_slots
    )
    return pa.array(day.astype(np.int32), pa.date32()), pa.array(slot.astype(np.int16))


def vehicle_names(vehicle: pa.ChunkedArray, vid: IntArray) -> pa.Array:
    """Return the text id of each vehicle number: text once per vehicle, not once per fix."""
    return _as_str(vehicle.take(pa.array(np.flatnonzero(np.diff(vid, prepend=-1)))))


def points_table(
    vehicle: pa.DictionaryArray,
    t: FloatArray,
    lon: FloatArray,
    lat: FloatArray,
    occupied: BoolArray | None,
    trip_id: IntArray,
) -> pa.Table:
    """Return the kept fixes, each with its trip (NULL if in no kept trip)."""
    return pa.table(
        {
            "vehicle_id": vehicle,
            "ts": _ms(t),
            "lon": lon,
            "lat": lat,
            "occupied": pa.array(occupied)
            if occupied is not None
            else pa.nulls(len(t), pa.bool_()),
            "trip_id": pa.array(trip_id, pa.int64(), mask=trip_id < 0),
        }
    )


def rejects_table(
    cand: pa.Table,
    files: pa.Array,
    names: pa.Array,
    vid: IntArray,
    t: FloatArray,
    lon: FloatArray,
    lat: FloatArray,
    code: npt.NDArray[np.int8],
) -> pa.Table:
    """Return the rows of ``cand`` with a reject code (an index into ``schema.REASONS``).

    ``vid``, ``t`` (UTC), ``lon``, ``lat`` and ``code`` are per row of ``cand``; ``names`` per
    vehicle number, ``files`` per file id.
    """
    rej = np.flatnonzero(code >= 0)
    fid = cand.column("fid").to_numpy().astype(np.int32, copy=False)
    return pa.table(
        {
            "source": coded(fid[rej], files),
            "line": cand.column("line").to_numpy()[rej],
            "vehicle_id": coded(vid[rej], names),
            "ts": _ms(t[rej]),
            "lon": lon[rej],
            "lat": lat[rej],
            "raw": pa.nulls(len(rej), pa.string()),
            "reason": coded(code[rej], REASON_TEXT),
        }
    )


REASON_TEXT = pa.array(schema.REASONS, pa.string())


def coded(index: npt.NDArray[np.integer], texts: pa.Array) -> pa.DictionaryArray:
    """Return ``texts[index]`` as a dictionary array (written as such by the rejects' sink)."""
    return pa.DictionaryArray.from_arrays(pa.array(index.astype(np.int32, copy=False)), texts)


def moves_table(mv: Moves, good: BoolArray, new_id: IntArray, cfg: IngestConfig) -> pa.Table:
    """Return the moves of the kept trips (``good`` per raw trip number, ids ``new_id``)."""
    keep = good[mv.trip]
    t_enter = mv.t_enter[keep]
    day, slot = day_slot(t_enter, cfg)
    traverse = mv.traverse_s[keep]
    return pa.table(
        {
            "trip_id": new_id[mv.trip[keep]],
            "step": mv.step[keep].astype(np.int32),
            "t_enter": _ms(t_enter),
            "day": day,
            "slot": slot,
            "row": mv.row[keep].astype(np.int16),
            "col": mv.col[keep].astype(np.int16),
            "direction": mv.direction[keep],
            "traverse_s": pa.array(traverse, mask=np.isnan(traverse)),
        }
    )


def trips_table(
    trip_id: IntArray,
    t: FloatArray,
    vehicle: pa.DictionaryArray,
    trip_key: pa.ChunkedArray,
    rows: IntArray,
    visits: Visits,
    good: BoolArray,
    n_cells: IntArray,
    cfg: IngestConfig,
) -> pa.Table:
    """Return one row per kept trip, from its fixes (``trip_id`` per fix) and its cell visits.

    ``t``, ``vehicle`` and ``rows`` (the batch row) are per kept fix, ``trip_key`` per batch
    row; ``good`` and ``n_cells`` per raw trip number, the numbering of ``visits``.
    """
    first, last = _first_last(trip_id)
    vf, vl = _first_last_visits(visits, good)
    start, end = t[first], t[last]
    day, slot = day_slot(start, cfg)
    return pa.table(
        {
            "trip_id": trip_id[first],
            "vehicle_id": _as_str(vehicle.take(pa.array(first))),
            "source_trip": pc.cast(trip_key, pa.string()).take(pa.array(rows[first])),
            "start": _ms(start),
            "end": _ms(end),
            "day": day,
            "slot": slot,
            "origin_row": visits.row[vf].astype(np.int16),
            "origin_col": visits.col[vf].astype(np.int16),
            "dest_row": visits.row[vl].astype(np.int16),
            "dest_col": visits.col[vl].astype(np.int16),
            "duration_s": end - start,
            "n_fixes": (last - first + 1).astype(np.int32),
            "n_cells": n_cells[good].astype(np.int32),
        }
    )


def _first_last(trip_id: IntArray) -> tuple[IntArray, IntArray]:
    """Return the first and the last fix of each kept trip (fixes of a trip are contiguous)."""
    in_trip = np.flatnonzero(trip_id >= 0)
    ids = trip_id[in_trip]
    if not len(ids):
        return in_trip, in_trip
    first = in_trip[np.concatenate(([True], ids[1:] != ids[:-1]))]
    last = in_trip[np.concatenate((ids[1:] != ids[:-1], [True]))]
    return first, last


def _first_last_visits(visits: Visits, good: BoolArray) -> tuple[IntArray, IntArray]:
    """Return the first and the last visit of each kept trip number (visits are ordered)."""
    vt = visits.trip
    v_first = np.flatnonzero(np.concatenate(([True], vt[1:] != vt[:-1]))) if len(vt) else vt
    v_last = np.flatnonzero(np.concatenate((vt[1:] != vt[:-1], [True]))) if len(vt) else vt
    order = np.searchsorted(vt[v_first], np.flatnonzero(good))
    return v_first[order], v_last[order]


def _ms(t: FloatArray) -> pa.Array:
    return pa.array(np.round(t * 1000).astype(np.int64), pa.timestamp("ms", tz="UTC"))


def _as_str(arr: pa.Array | pa.ChunkedArray) -> pa.Array:
    if isinstance(arr, pa.ChunkedArray):
        arr = arr.combine_chunks()
    if pa.types.is_dictionary(arr.type):
        arr = arr.dictionary_decode()
    return pc.cast(arr, pa.string())
