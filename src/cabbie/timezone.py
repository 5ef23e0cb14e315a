"""Vectorised UTC <-> local time conversion for a named time zone.

Offsets are looked up per hour from a small table built with :mod:`zoneinfo`, so converting
tens of millions of timestamps is one gather instead of a per-row time-zone call.
"""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

import numpy as np
import numpy.typing as npt

from cabbie.errors import CabbieError

_HOUR = 3600


class TimeZoneError(CabbieError):
    """An unknown time-zone name."""


def zone(name: str) -> ZoneInfo:
    """Return the ZoneInfo for ``name`` or raise TimeZoneError naming it."""
    try:
        return ZoneInfo(name)
    except (ZoneInfoNotFoundError, ValueError) as exc:
        raise TimeZoneError(
            f"unknown time zone {name!r} (use an IANA name such as 'Asia/Shanghai' or 'UTC')"
        ) from exc


def _hour_table(first_hour: int, last_hour: int, tz: ZoneInfo, *, local: bool) -> np.ndarray:
    hours = range(first_hour - 1, last_hour + 2)
    if local:  # offset of a naive local wall-clock hour (first occurrence when ambiguous)
        base = datetime(1970, 1, 1)
        offs = [tz.utcoffset(base + timedelta(hours=h)) for h in hours]
    else:
        offs = [tz.utcoffset(datetime.fromtimestamp(h * _HOUR, UTC)) for h in hours]
    return np.array([o.total_seconds() if o is not None else 0 for o in offs], dtype=np.int64)


def utc_offsets(t_utc: npt.NDArray[np.floating], tz_name: str) -> npt.NDArray[np.int64]:
    """Return the offset in seconds (local - UTC) at each UTC epoch-second timestamp."""
    return _offsets(t_utc, tz_name, local=False)


def local_to_utc(t_local: npt.NDArray[np.floating], tz_name: str) -> npt.NDArray[np.float64]:
    """Return UTC epoch seconds for naive local epoch-second timestamps in ``tz_name``."""
    return np.asarray(t_local, dtype=np.float64) - _offsets(t_local, tz_name, local=True)


def _offsets(t: npt.NDArray[np.floating], tz_name: str, *, local: bool) -> npt.NDArray[np.int64]:
    t = np.asarray(t, dtype=np.float64)
    if t.size == 0:
        return np.zeros(0, dtype=np.int64)
    if tz_name.upper() == "UTC":
        return np.zeros(t.shape, dtype=np.int64)
    tz = zone(tz_name)
    hours = np.floor(t / _HOUR).astype(np.int64)
    lo, hi = int(hours.min()), int(hours.max())
    if hi - lo < 100_000:  # dense table: one gather
        return _hour_table(lo, hi, tz, local=local)[hours - lo + 1]
    uniq, inverse = np.unique(hours, return_inverse=True)  # sparse spread of years
    table = np.array([_hour_table(int(h), int(h), tz, local=local)[1] for h in uniq])
    return table[inverse]


def seconds_of_day(t_utc: npt.NDArray[np.floating], tz_name: str) -> npt.NDArray[np.float64]:
    """Return local seconds after midnight of UTC epoch-second timestamps."""
    t = np.asarray(t_utc, dtype=np.float64)
    return np.asarray((t + utc_offsets(t, tz_name)) % 86400, dtype=np.float64)
