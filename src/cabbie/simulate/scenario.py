"""``cabbie simulate city``: generate the built-in city's GPS fixes and truth, then ingest them.

RUN/input/fixes.parquet   the GPS fixes, as a user's data would look (generic Parquet format)
RUN/truth/ttm.npz         the true maps, same grid and slots as RUN/ttm.npz (TrafficMaps format)
RUN/truth/city.npz        passable cells, arterials, free-flow and typical (pattern) maps
RUN/truth/trips.parquet   every simulated trip: vehicle, driver kind, origin, destination, times
RUN/truth/paths.parquet   the cells each driver actually drove, with entry times
RUN/...                   the normal ingest of RUN/input (points, trips, moves, ttm.npz, demos)
RUN/report/scenario.md    the scenario report (numbers and figures), see :mod:`simulate.report`
"""

from __future__ import annotations

import time
from datetime import date, timedelta
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from cabbie.ingest.config import IngestConfig
from cabbie.ingest.job import IngestRequest, run_ingest
from cabbie.maps import TrafficMaps
from cabbie.progress import Progress, renamed
from cabbie.run import atomic_path, claim_run, fingerprint, write_json, write_npz, write_parquet
from cabbie.simulate.city import CityConfig, build_city, day_factors, pattern_maps, true_maps
from cabbie.simulate.drivers import DayTrips, assign_vehicles, drive_days, gps_fixes
from cabbie.simulate.files import CityRun
from cabbie.simulate.report import scenario_report
from cabbie.timezone import local_to_utc

TZ = "Asia/Shanghai"


def weekdays(start: str, n: int) -> list[date]:
    """Return ``n`` weekdays from ``start`` (YYYY-MM-DD) on."""
    d, out = date.fromisoformat(start), list[date]()
    while len(out) < n:
        if d.weekday() < 5:
            out.append(d)
        d += timedelta(days=1)
    return out


def generate(cfg: CityConfig, run: Path, progress: Progress | None = None) -> dict[str, Any]:
    """Write RUN/input and RUN/truth for ``cfg``; return a summary of what was generated."""
    files = CityRun(run)
    t0 = time.perf_counter()
    rng = np.random.default_rng(cfg.seed)
    city = build_city(cfg)
    days = day_factors(cfg, city, rng)
    truth = true_maps(cfg, city, days, rng)
    pattern = pattern_maps(cfg, city)
    dates = weekdays(cfg.start_date, cfg.days)
    files.input_dir.mkdir(parents=True, exist_ok=True)
    files.truth_dir.mkdir(parents=True, exist_ok=True)

    fixes_path = files.input_fixes
    trip_tables, path_tables = [], []
    n_fixes = 0
    next_vehicle = 0
    with atomic_path(fixes_path) as tmp:
        writer: pq.ParquetWriter | None = None
        try:
            all_trips = drive_days(cfg, city, truth, pattern, rng)
            for di, day in enumerate(dates):
                trips = all_trips[di]
                midnight = float(np.datetime64(day, "s").astype(np.int64))
                offset = (
                    midnight - local_to_utc(np.array([midnight + 12 * 3600]), TZ)[0] + 12 * 3600
                )
                fleet = max(1, cfg.trips_per_day // 8)
                vehicle = assign_vehicles(trips.depart, trips.arrive + 150.0, fleet) + 1
                fixes = gps_fixes(
                    cfg, city, trips, midnight, np.full(len(trips.depart), offset), vehicle, rng
                )
                if writer is None:
                    writer = pq.ParquetWriter(tmp, fixes.schema, compression="zstd")
                writer.write_table(fixes)
                n_fixes += len(fixes)
                trip_tables.append(
                    _trip_table(di, day, trips, vehicle, midnight - offset, next_vehicle)
                )
                path_tables.append(_path_table(di, trips, midnight - offset))
                next_vehicle += len(trips.depart)
                if progress:
                    progress("simulate", di + 1, len(dates))
        finally:
            if writer is not None:
                writer.close()

    maps = TrafficMaps(
        ttm=truth,
        count=np.isfinite(truth).astype(np.int32),
        day=np.array(dates, dtype="datetime64[D]"),
        slot_start=(cfg.hours[0] * 3600 + np.arange(cfg.n_slots) * cfg.slot_s).astype(np.int64),
        grid=city.grid,
        slot_s=cfg.slot_s,
        tz=TZ,
        stat="truth",
    )
    maps.save(files.truth_ttm)
    write_npz(
        files.truth_city,
        passable=city.passable,
        arterial=city.arterial,
        free=np.where(np.isfinite(city.free), city.free, np.nan).astype(np.float32),
        pattern=np.where(np.isfinite(pattern), pattern, np.nan).astype(np.float32),
        business=city.business,
        residential=city.residential,
    )
    trips_all = pa.concat_tables(trip_tables)
    write_parquet(trips_all, files.truth_trips)
    write_parquet(pa.concat_tables(path_tables), files.truth_paths)
    summary = {
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(cfg).items()},
        "fixes": n_fixes,
        "trips": len(trips_all),
        "days": [str(d) for d in dates],
        "reached_share": float(np.mean(trips_all["reached"].to_numpy())),
        "vehicles": len(set(trips_all["vehicle_id"].to_pylist())),
        "incidents": sum(len(f.incidents) for f in days),
        "rainy_days": sum(f.rain for f in days),
        "seconds": time.perf_counter() - t0,
    }
    write_json(files.truth_summary, summary)
    return summary


def _trip_table(
    di: int, day: date, trips: DayTrips, vehicle: np.ndarray, midnight_utc: float, first_id: int
) -> pa.Table:
    n = len(trips.depart)
    ms = pa.timestamp("ms", tz="UTC")
    return pa.table(
        {
            "sim_trip": pa.array(first_id + np.arange(n), pa.int64()),
            "day_index": pa.array(np.full(n, di), pa.int32()),
            "day": pa.array([day] * n, pa.date32()),
            "vehicle_id": pa.array(vehicle, pa.int64()),
            "naive": trips.naive,
            "origin": pa.array(trips.origin, pa.int32()),
            "dest": pa.array(trips.dest, pa.int32()),
            "depart": pa.array(np.round((midnight_utc + trips.depart) * 1000).astype(np.int64), ms),
            "arrive": pa.array(np.round((midnight_utc + trips.arrive) * 1000).astype(np.int64), ms),
            "duration_s": trips.arrive - trips.depart,
            "reached": trips.reached,
        }
    )


def _path_table(di: int, trips: DayTrips, midnight_utc: float) -> pa.Table:
    return pa.table(
        {
            "day_index": pa.array(np.full(len(trips.path_trip), di), pa.int32()),
            "trip": pa.array(trips.path_trip, pa.int32()),
            "node": pa.array(trips.path_node, pa.int32()),
            "t_enter": pa.array(
                np.round((midnight_utc + trips.path_t) * 1000).astype(np.int64),
                pa.timestamp("ms", tz="UTC"),
            ),
        }
    )


def simulate_city(
    cfg: CityConfig,
    run: Path,
    *,
    progress: Progress | None = None,
    report: bool = True,
    force: bool = False,
) -> dict[str, Any]:
    """Generate the scenario, ingest its fixes into RUN and write the scenario report.

    RUN must be new, empty or a built-in city of the same settings (``run.claim_run``); with
    ``force`` any other cabbie run there is replaced."""
    files = CityRun(run)
    claim_run(files.root, "city", fingerprint({"city": vars(cfg)}), force=force)
    summary = generate(cfg, run, progress)
    icfg = IngestConfig(tz=TZ, slot_s=cfg.slot_s, hours=cfg.hours)
    rows, cols = cfg.grid_size
    manifest = run_ingest(
        IngestRequest(
            "parquet",
            files.input_fixes,
            files.root,
            bbox=cfg.bbox,
            size=f"{rows}x{cols}",
            cfg=icfg,
        ),
        progress=renamed(progress, "ingest") if progress else None,
    )
    summary["ingest"] = manifest["stages"]
    if report:
        summary["report"] = scenario_report(run)
    write_json(files.truth_summary, summary)
    return summary
