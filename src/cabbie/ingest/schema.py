"""The canonical fix table every reader produces, and the reject reasons.

A reader yields a DuckDB relation with the columns of :data:`SOURCE_COLUMNS`:

- ``fid``: index into the reader's file list, ``line``: line (text) or record number (1-based),
- ``vehicle``: vehicle id (any type; sorted on as is, written as a string),
- ``t``: UTC epoch seconds (DOUBLE), ``lon``, ``lat`` (DOUBLE),
- ``occupied`` (BOOLEAN, NULL when the source has no occupancy flag),
- ``trip_key`` (VARCHAR, NULL unless the source defines trips, e.g. Porto's TRIP_ID),
- ``raw`` (VARCHAR, the input text, only for rows that could not be parsed),
- ``reason`` (VARCHAR, NULL for a parsed row, else the reject reason).
"""

from __future__ import annotations

import pyarrow as pa

from cabbie.errors import CabbieError

SOURCE_COLUMNS = (
    "fid",
    "line",
    "vehicle",
    "t",
    "lon",
    "lat",
    "occupied",
    "trip_key",
    "raw",
    "reason",
)

# Reject reasons, in the order cleaning applies them; a row gets the first that applies.
UNPARSEABLE = "unparseable"  # a line or value that cannot be read as a fix
NO_FIXES = "no_fixes"  # a record that carries no fix at all (Porto: empty POLYLINE)
MISSING_DATA = "missing_data"  # Porto MISSING_DATA=True: timestamps past the gap are unknown
INVALID_TIME = "invalid_time"  # timestamp outside 1980..2100
INVALID_COORDINATE = "invalid_coordinate"  # (0, 0), NaN or outside [-180, 180] x [-90, 90]
OUTSIDE_BBOX = "outside_bbox"
NOT_WEEKDAY = "not_weekday"  # weekends, unless --all-days
HOLIDAY = "holiday"  # a weekday named by --holidays (weekday runs only)
OUTSIDE_HOURS = "outside_hours"  # outside --hours (local time)
DUPLICATE = "duplicate"  # same vehicle, time and position as an earlier fix
TIME_CONFLICT = "time_conflict"  # same vehicle and time as an earlier fix but another position
SPEED_JUMP = "speed_jump"  # a fix both reached and left faster than --max-speed (a spike)

REASONS = (
    UNPARSEABLE,
    NO_FIXES,
    MISSING_DATA,
    INVALID_TIME,
    INVALID_COORDINATE,
    OUTSIDE_BBOX,
    NOT_WEEKDAY,
    HOLIDAY,
    OUTSIDE_HOURS,
    DUPLICATE,
    TIME_CONFLICT,
    SPEED_JUMP,
)

MIN_EPOCH_S = 315_532_800.0  # 1980-01-01
MAX_EPOCH_S = 4_102_444_800.0  # 2100-01-01

POINTS_SCHEMA = pa.schema(
    [
        ("vehicle_id", pa.dictionary(pa.int32(), pa.string())),  # text, dictionary-encoded
        ("ts", pa.timestamp("ms", tz="UTC")),
        ("lon", pa.float64()),
        ("lat", pa.float64()),
        ("occupied", pa.bool_()),
        ("trip_id", pa.int64()),  # NULL: the fix is clean but belongs to no kept trip
    ]
)

REJECTS_SCHEMA = pa.schema(
    [
        ("source", pa.string()),
        ("line", pa.int64()),
        ("vehicle_id", pa.string()),
        ("ts", pa.timestamp("ms", tz="UTC")),
        ("lon", pa.float64()),
        ("lat", pa.float64()),
        ("raw", pa.string()),
        ("reason", pa.string()),
    ]
)

TRIPS_SCHEMA = pa.schema(
    [
        ("trip_id", pa.int64()),
        ("vehicle_id", pa.string()),
        ("source_trip", pa.string()),
        ("start", pa.timestamp("ms", tz="UTC")),
        ("end", pa.timestamp("ms", tz="UTC")),
        ("day", pa.date32()),
        ("slot", pa.int16()),
        ("origin_row", pa.int16()),
        ("origin_col", pa.int16()),
        ("dest_row", pa.int16()),
        ("dest_col", pa.int16()),
        ("duration_s", pa.float64()),
        ("n_fixes", pa.int32()),
        ("n_cells", pa.int32()),
    ]
)
MOVES_SCHEMA = pa.schema(
    [
        ("trip_id", pa.int64()),
        ("step", pa.int32()),
        ("t_enter", pa.timestamp("ms", tz="UTC")),
        ("day", pa.date32()),
        ("slot", pa.int16()),
        ("row", pa.int16()),
        ("col", pa.int16()),
        ("direction", pa.int8()),
        ("traverse_s", pa.float64()),
    ]
)


class InputError(CabbieError):
    """An input that cannot be read at all; the message names the file (and line)."""
