"""A generated taxi-fix sample in the generic Parquet format (for the demo, tests, benchmarks).

Not the built-in city (which simulates traffic and experienced drivers): this is the raw-fix
shape of a fleet only. Each vehicle-day is a smooth random drive from 08:00 to 20:00 local time
(heading that drifts, speed 15-45 km/h, reflected at the bbox edges), sampled every ~30 s with
jitter, 15 m position noise, alternating occupied / empty spells of 5-30 minutes, and a few
garbage fixes (0,0 points, spikes, exact duplicates) so that cleaning has work to do.
"""

from __future__ import annotations

from collections.abc import Iterator
from datetime import date, timedelta
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from cabbie.errors import CabbieError
from cabbie.grid import PRESETS
from cabbie.timezone import local_to_utc

_M_PER_DEG = 111_320.0


def _weekdays(start: date, n: int) -> list[date]:
    days: list[date] = []
    d = start
    while len(days) < n:
        if d.weekday() < 5:
            days.append(d)
        d += timedelta(days=1)
    return days


def sample_fixes(
    n_fixes: int,
    *,
    seed: int = 0,
    bbox: tuple[float, float, float, float] | None = None,
    interval_s: float = 30.0,
    tz: str = "Asia/Shanghai",
    start: date = date(2026, 3, 2),
    vehicles_per_day: int = 400,
    block: int = 200,
) -> Iterator[pa.Table]:
    """Yield tables (vehicle_id, ts, lon, lat, occupied) with about ``n_fixes`` rows in all."""
    rng = np.random.default_rng(seed)
    min_lon, min_lat, max_lon, max_lat = bbox or PRESETS["beijing-4th-ring"]
    per_day = int(12 * 3600 / interval_s)
    n_vd = max(1, int(np.ceil(n_fixes / per_day)))
    days = _weekdays(start, int(np.ceil(n_vd / vehicles_per_day)))
    made = 0
    for b0 in range(0, n_vd, block):
        vd = np.arange(b0, min(n_vd, b0 + block))
        steps = min(per_day, int(np.ceil((n_fixes - made) / len(vd))))
        table = _block(
            rng,
            vd,
            steps,
            days,
            vehicles_per_day,
            interval_s,
            tz,
            (min_lon, min_lat, max_lon, max_lat),
        )
        table = table.slice(0, n_fixes - made)
        made += len(table)
        yield table
        if made >= n_fixes:
            break


def _block(
    rng: np.random.Generator,
    vd: np.ndarray,
    steps: int,
    days: list[date],
    per_day: int,
    interval_s: float,
    tz: str,
    bbox: tuple[float, float, float, float],
) -> pa.Table:
    v, n = len(vd), steps
    min_lon, min_lat, max_lon, max_lat = bbox
    lat0 = np.radians((min_lat + max_lat) / 2)
    dt = interval_s * rng.uniform(0.7, 1.3, (v, n))
    t = np.cumsum(dt, axis=1) - dt[:, :1]
    heading = rng.uniform(0, 2 * np.pi, (v, 1)) + np.cumsum(rng.normal(0, 0.25, (v, n)), axis=1)
    speed = rng.uniform(15, 45, (v, 1)) / 3.6 * rng.uniform(0.3, 1.2, (v, n))
    dx = np.cos(heading) * speed * dt / (_M_PER_DEG * np.cos(lat0))
    dy = np.sin(heading) * speed * dt / _M_PER_DEG
    lon = _reflect(rng.uniform(min_lon, max_lon, (v, 1)) + np.cumsum(dx, axis=1), min_lon, max_lon)
    lat = _reflect(rng.uniform(min_lat, max_lat, (v, 1)) + np.cumsum(dy, axis=1), min_lat, max_lat)
    lon = lon + rng.normal(0, 15 / (_M_PER_DEG * np.cos(lat0)), (v, n))
    lat = lat + rng.normal(0, 15 / _M_PER_DEG, (v, n))
    spell = np.floor((t + rng.uniform(0, 1800, (v, 1))) / rng.uniform(300, 1800, (v, 1)))
    occupied = (spell.astype(np.int64) + vd[:, None]) % 2 == 0

    garbage = rng.random((v, n))
    lon = np.where(garbage < 0.001, 0.0, lon)
    lat = np.where(garbage < 0.001, 0.0, lat)
    spike = (garbage >= 0.001) & (garbage < 0.002)
    lon = np.where(spike, lon + 0.05, lon)

    day_of = np.array([np.datetime64(days[i], "s").astype(np.int64) for i in vd // per_day])
    local = day_of[:, None] + 8 * 3600 + rng.uniform(0, 600, (v, 1)) + t
    ts = local_to_utc(local.ravel(), tz)
    vehicle = np.repeat(vd % per_day + 1, n)
    dup = np.flatnonzero(garbage.ravel() > 0.9995)  # exact duplicate fixes
    order = np.sort(np.concatenate([np.arange(v * n), dup]))
    keep = (ts[order] - ts.min()) >= 0
    order = order[keep]
    return pa.table(
        {
            "vehicle_id": pa.array(vehicle[order], pa.int64()),
            "ts": pa.array(
                np.round(ts[order] * 1000).astype(np.int64), pa.timestamp("ms", tz="UTC")
            ),
            "lon": lon.ravel()[order],
            "lat": lat.ravel()[order],
            "occupied": occupied.ravel()[order],
        }
    )


def _reflect(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    span = hi - lo
    y = np.mod(x - lo, 2 * span)
    return lo + np.where(y > span, 2 * span - y, y) * 0.999 + span * 0.0005


def write_sample(path: Path, n_fixes: int, *, seed: int = 0, **kwargs: object) -> int:
    """Write a generated sample of about ``n_fixes`` rows to a Parquet file; return its rows.

    CabbieError for a seed numpy's generator refuses or a count below 1 (nothing is written)."""
    if not 0 <= seed < 2**32:
        raise CabbieError(f"--seed {seed}: need 0 .. {2**32 - 1}")
    if n_fixes < 1:
        raise CabbieError(f"--fixes {n_fixes}: need at least 1")
    path.parent.mkdir(parents=True, exist_ok=True)
    writer: pq.ParquetWriter | None = None
    rows = 0
    try:
        for table in sample_fixes(n_fixes, seed=seed, **kwargs):  # type: ignore[arg-type]
            if writer is None:
                writer = pq.ParquetWriter(path, table.schema, compression="zstd")
            writer.write_table(table)
            rows += len(table)
    finally:
        if writer is not None:
            writer.close()
    return rows
