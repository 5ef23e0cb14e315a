"""``cabbie simulate sumo``: a SUMO city's taxi GPS and truth in the city's layout, ingested.

RUN/input/fixes.parquet   the taxis' GPS fixes (vehicle_id, ts, lon, lat, occupied), as a user's
                          data would look (generic Parquet format)
RUN/truth/ttm.npz         the true maps from SUMO's per-slot edge times (:mod:`truth`), same grid,
                          slots and format as the built-in city's
RUN/truth/trips.parquet   every fare: taxi, pickup and drop-off cells, times, reached
RUN/truth/routes.parquet  every arrived fare's driven SUMO edges with their exit times (UTC)
RUN/truth/etm.npz         the true edge maps [day, slot, edge] (edgeData; free-flow where no
                          vehicle passed), edges in the order of RUN/roads/edges.parquet
RUN/truth/scenario.json   settings, counts, incidents, timings, vehicle-updates/s
RUN/roads/                the net's road network (``cabbie roads``: nodes, edges)
RUN/sumo/                 the net, the equilibrium, one folder per simulated day (kept: a re-run
                          with the same settings simulates only the days not done yet)
RUN/...                   the normal ingest of RUN/input (points, trips, moves, ttm.npz, demos);
                          manifest.json gets the simulation's numbers under "sumo"
"""

from __future__ import annotations

import time
from collections.abc import Callable
from datetime import date
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from cabbie.grid import Grid
from cabbie.ingest.config import IngestConfig
from cabbie.ingest.job import IngestRequest, run_ingest
from cabbie.maps import TrafficMaps, peak_mask
from cabbie.progress import Progress, renamed
from cabbie.roads.job import build_roads, write_truth_etm
from cabbie.run import (
    claim_run,
    fingerprint,
    read_json,
    read_npz,
    write_json,
    write_npz,
    write_parquet,
)
from cabbie.simulate.drivers import assign_vehicles
from cabbie.simulate.report import gps_vs_truth, predictor_errors
from cabbie.simulate.scenario import weekdays
from cabbie.simulate.sumo.config import SPIDER, SumoConfig
from cabbie.simulate.sumo.day import DayResult, simulate_day, vehroute_file
from cabbie.simulate.sumo.demand import Equilibrium, day_factors, equilibrium, replay
from cabbie.simulate.sumo.files import SumoRun
from cabbie.simulate.sumo.fleet import fares, gps, history
from cabbie.simulate.sumo.network import build_net, grid_bbox, read_network
from cabbie.simulate.sumo.roads import Network
from cabbie.simulate.sumo.truth import move_times, read_vehroutes
from cabbie.timezone import local_to_utc

Say = Callable[[str], None]
MADE_BY = "cabbie simulate sumo"
_DAY_KEYS = (
    "depart",
    "arrive",
    "sample_fare",
    "sample_t",
    "sample_lon",
    "sample_lat",
    "sample_occupied",
    "tt",
    "fare_origin",
    "fare_dest",
)


def simulate_sumo(
    cfg: SumoConfig,
    run: Path,
    *,
    progress: Progress | None = None,
    say: Say = print,
    force: bool = False,
) -> dict[str, Any]:
    """Simulate the scenario into RUN (resuming the days done), write RUN/input and RUN/truth,
    ingest the fixes; return the summary (also in RUN/truth/scenario.json). RUN must be new,
    empty or a SUMO run of the same settings (``run.claim_run``); with ``force`` any other
    cabbie run there is replaced."""
    files = SumoRun(run)
    t0 = time.perf_counter()
    base = fingerprint({"sumo": cfg.settings()}, *([] if cfg.net == SPIDER else [Path(cfg.net)]))
    claim_run(files.root, "sumo", base, force=force)
    net_file = files.net_dir / "net.net.xml"
    if not files.stage_done(files.net_dir, base):
        files.clear_done(files.net_dir)
        build_net(cfg, files.net_dir)
        files.mark_done(files.net_dir, base, stage="net")
    net = read_network(net_file)
    bbox = grid_bbox(cfg, net)
    eq = equilibrium(
        cfg, net_file, net, files.equilibrium_dir, np.random.default_rng([cfg.seed, 1])
    )
    say(f"sumo: net of {len(net.edges)} edges, equilibrium of {len(eq.trips):,} template trips")
    days: list[DayResult] = []
    stats: list[dict[str, Any]] = []
    for d in range(cfg.days):
        days.append(_day(cfg, files, net_file, net, eq, d, [x.tt for x in days], base, progress))
        stats.append(read_json(files.day_dir(d) / "stage.json", made_by=MADE_BY))
        if progress:
            progress("sumo days", d + 1, cfg.days)
    summary = _write_outputs(cfg, files, net, days, stats, bbox)
    summary["seconds"] = time.perf_counter() - t0
    say(
        f"sumo: {cfg.days} days, {summary['vehicle_seconds']:,.0f} vehicle-seconds in "
        f"{summary['sim_wall_s']:.0f} s: {summary['vehicle_updates_per_s']:,.0f} vehicle-updates/s"
    )
    rows, cols = cfg.grid_size
    manifest = run_ingest(
        IngestRequest(
            "parquet",
            files.input_fixes,
            files.root,
            bbox=bbox,
            size=f"{rows}x{cols}",
            cfg=IngestConfig(tz=cfg.tz, slot_s=cfg.slot_s, hours=cfg.hours),
        ),
        force=True,  # RUN/input is inside RUN, so the ingest's own input check cannot see it
        progress=renamed(progress, "ingest") if progress else None,
    )
    summary["ingest"] = manifest["stages"]
    summary["roads"] = build_roads(files.root, net_file, "sumo")
    write_truth_etm(files.root, np.stack([r.tt for r in days]), net.edges)
    manifest = files.read_manifest()
    summary.update(truth_report(files))
    write_json(files.truth_summary, summary)
    manifest["sumo"] = {k: v for k, v in summary.items() if k not in ("ingest", "per_day")}
    write_json(files.manifest, manifest)
    return summary


def truth_report(files: SumoRun) -> dict[str, Any]:
    """Return how the true maps move (the built-in city's scenario numbers: slot-to-slot change,
    errors of copy-current and of the 4-day mean, peak and off-peak) and how the GPS-built maps
    compare with them (coverage, relative error, median ratio GPS / truth)."""
    truth = TrafficMaps.load(files.truth_ttm)
    pred = predictor_errors(truth.ttm.astype(np.float64), peak_mask(truth.slot_start))
    gps = TrafficMaps.load(files.ttm).on_days(truth.day)
    both = np.isfinite(gps) & np.isfinite(truth.ttm)
    vs = gps_vs_truth(files.root, truth, (8,))[0]
    vs["ratio_median"] = float(np.median(gps[both] / truth.ttm[both])) if both.any() else None
    return {"predictors": {k: v for k, v in pred.items() if k != "by_slot"}, "gps_vs_truth": vs}


def _day(
    cfg: SumoConfig,
    files: SumoRun,
    net_file: Path,
    net: Network,
    eq: Equilibrium,
    d: int,
    previous: list[np.ndarray],
    base: str,
    progress: Progress | None,
) -> DayResult:
    """Return day ``d``, simulated now or kept from an earlier run with the same settings."""
    folder = files.day_dir(d)
    fp = fingerprint({"base": base, "day": d})
    if (
        files.stage_done(folder, fp)
        and files.day_npz(d).exists()
        and vehroute_file(folder).exists()
    ):
        return _load_day(files.day_npz(d))
    files.clear_done(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng([cfg.seed, 2, d])
    factors = day_factors(cfg, net, rng)
    n_bg = replay(eq, factors, cfg, rng, folder / "background.rou.xml")
    day_fares = fares(cfg, net, factors, rng)
    result = simulate_day(
        cfg,
        net_file,
        net,
        day_fares,
        factors,
        history(previous, eq.tt),
        folder,
        seed=int(rng.integers(2**31)),
        background=n_bg,
        progress=progress,
    )
    write_npz(
        files.day_npz(d),
        **{k: getattr(result, k) for k in _DAY_KEYS[:8]},
        fare_origin=day_fares.origin,
        fare_dest=day_fares.dest,
    )
    files.mark_done(
        folder,
        fp,
        stage="day",
        vehicle_seconds=result.vehicle_seconds,
        wall_s=result.wall_s,
        background=n_bg,
        fares=len(day_fares),
        teleports=result.teleports,
        level=factors.level,
        shift_h=factors.shift_h,
        incidents=[vars(i) for i in factors.incidents],
    )
    return result


def _load_day(path: Path) -> DayResult:
    z = read_npz(path, _DAY_KEYS, made_by=MADE_BY)
    return DayResult(
        **{k: z[k] for k in _DAY_KEYS[:8]},
        vehicle_seconds=0.0,
        wall_s=0.0,
        background=0,
        teleports=0,
    )


def _write_outputs(
    cfg: SumoConfig,
    files: SumoRun,
    net: Network,
    days: list[DayResult],
    stats: list[dict[str, Any]],
    bbox: str,
) -> dict[str, Any]:
    """Write RUN/input/fixes.parquet, RUN/truth/ttm.npz and trips.parquet; return the summary."""
    grid = Grid.from_spec(bbox, f"{cfg.grid_size[0]}x{cfg.grid_size[1]}")
    dates = weekdays(cfg.start_date, cfg.days)
    fixes, trips, routes = [], [], []
    first_trip = 0
    for d, (day, result) in enumerate(zip(dates, days, strict=True)):
        midnight = float(np.datetime64(day, "s").astype(np.int64))
        utc0 = float(local_to_utc(np.array([midnight + 12 * 3600]), cfg.tz)[0]) - 12 * 3600
        driven = read_vehroutes(vehroute_file(files.day_dir(d)))
        f, t, r = _day_tables(cfg, grid, d, day, result, utc0, first_trip, driven)
        fixes.append(f)
        trips.append(t)
        routes.append(r)
        first_trip += len(result.depart)
    files.input_dir.mkdir(parents=True, exist_ok=True)
    files.truth_dir.mkdir(parents=True, exist_ok=True)
    fix_table = pa.concat_tables(fixes)
    write_parquet(fix_table, files.input_fixes)
    trip_table = pa.concat_tables(trips)
    write_parquet(trip_table, files.truth_trips)
    write_parquet(pa.concat_tables(routes), files.truth_routes)
    truth = np.stack([move_times(grid, net, r.tt) for r in days])
    TrafficMaps(
        ttm=truth.astype(np.float32),
        count=np.isfinite(truth).astype(np.int32),
        day=np.array(dates, dtype="datetime64[D]"),
        slot_start=(cfg.hours[0] * 3600 + np.arange(cfg.n_slots) * cfg.slot_s).astype(np.int64),
        grid=grid,
        slot_s=cfg.slot_s,
        tz=cfg.tz,
        stat="truth",
    ).save(files.truth_ttm)
    veh_s = float(sum(s["vehicle_seconds"] for s in stats))
    wall = float(sum(s["wall_s"] for s in stats))
    reached = trip_table["reached"].to_numpy()
    return {
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(cfg).items()},
        "model": "microscopic" if cfg.micro else "mesoscopic",
        "edges": len(net.edges),
        "bbox": bbox,
        "days": [str(x) for x in dates],
        "fixes": len(fix_table),
        "fares": len(trip_table),
        "reached_share": float(np.mean(reached)) if len(reached) else 0.0,
        "taxis": len(set(trip_table["vehicle_id"].to_pylist())),
        "background_vehicles": int(sum(s["background"] for s in stats)),
        "incidents": int(sum(len(s["incidents"]) for s in stats)),
        "teleports": int(sum(s["teleports"] for s in stats)),
        "vehicle_seconds": veh_s,
        "sim_wall_s": wall,
        "vehicle_updates_per_s": veh_s / wall if wall > 0 else 0.0,
        "truth_coverage": float(np.isfinite(truth).mean()),
        "per_day": stats,
    }


def _day_tables(
    cfg: SumoConfig,
    grid: Grid,
    d: int,
    day: date,
    r: DayResult,
    utc0: float,
    first_trip: int,
    driven: list[tuple[int, float, float, list[str], list[float]]],
) -> tuple[pa.Table, pa.Table, pa.Table]:
    """Return one day's GPS fixes, fare table (fares that never left are dropped) and the
    driven routes of the fares that arrived (``driven``: :func:`truth.read_vehroutes`)."""
    rng = np.random.default_rng([cfg.seed, 3, d])
    went = np.isfinite(r.depart)
    end = np.where(np.isfinite(r.arrive), r.arrive, cfg.end_s)
    vehicle = np.zeros(len(r.depart), dtype=np.int64)
    idx = np.flatnonzero(went)
    vehicle[idx] = assign_vehicles(r.depart[idx], end[idx] + 150.0, cfg.fleet) + 1
    keep = went[r.sample_fare] & np.isfinite(r.sample_lon) & np.isfinite(r.sample_lat)
    lon, lat, kept = gps(cfg, r.sample_lon[keep], r.sample_lat[keep], rng)
    ts = np.round((utc0 + r.sample_t[keep][kept]) * 1000).astype(np.int64)
    ms = pa.timestamp("ms", tz="UTC")
    fixes = pa.table(
        {
            "vehicle_id": pa.array(vehicle[r.sample_fare[keep][kept]], pa.int64()),
            "ts": pa.array(ts, ms),
            "lon": lon[kept],
            "lat": lat[kept],
            "occupied": r.sample_occupied[keep][kept],
        }
    )
    valid = np.isfinite(r.sample_lon) & np.isfinite(r.sample_lat)
    first = _first_fix(r.sample_fare, r.sample_t, valid, len(r.depart))
    o_row, o_col = grid.cell_of(*_clip(grid, r.sample_lon[first], r.sample_lat[first]))
    last = _last_fix(r.sample_fare, r.sample_t, r.sample_occupied & valid, len(r.depart))
    d_row, d_col = grid.cell_of(*_clip(grid, r.sample_lon[last], r.sample_lat[last]))
    n = len(idx)
    trips = pa.table(
        {
            "sim_trip": pa.array(first_trip + idx, pa.int64()),
            "day_index": pa.array(np.full(n, d), pa.int32()),
            "day": pa.array([day] * n, pa.date32()),
            "vehicle_id": pa.array(vehicle[idx], pa.int64()),
            "naive": np.zeros(n, dtype=bool),
            "origin": pa.array(grid.node(o_row, o_col)[idx], pa.int32()),
            "dest": pa.array(grid.node(d_row, d_col)[idx], pa.int32()),
            "depart": pa.array(np.round((utc0 + r.depart[idx]) * 1000).astype(np.int64), ms),
            "arrive": pa.array(np.round((utc0 + end[idx]) * 1000).astype(np.int64), ms),
            "duration_s": end[idx] - r.depart[idx],
            "reached": np.isfinite(r.arrive[idx]),
        }
    )
    return fixes, trips, _routes_table(driven, vehicle, first_trip, utc0)


def _routes_table(
    driven: list[tuple[int, float, float, list[str], list[float]]],
    vehicle: np.ndarray,
    first_trip: int,
    utc0: float,
) -> pa.Table:
    """Return RUN/truth/routes.parquet's rows of one day: each arrived fare's taxi, times (UTC)
    and driven edges with the time each was left."""
    ms = pa.timestamp("ms", tz="UTC")

    def utc(seconds: list[float]) -> np.ndarray:
        return np.round((utc0 + np.asarray(seconds, dtype=np.float64)) * 1000).astype(np.int64)

    return pa.table(
        {
            "sim_trip": pa.array([first_trip + f for f, *_ in driven], pa.int64()),
            "vehicle_id": pa.array([int(vehicle[f]) for f, *_ in driven], pa.int64()),
            "depart": pa.array(utc([x[1] for x in driven]), ms),
            "arrive": pa.array(utc([x[2] for x in driven]), ms),
            "edges": pa.array([x[3] for x in driven], pa.list_(pa.string())),
            "exit_times": pa.ListArray.from_arrays(
                pa.array(np.cumsum([0] + [len(x[4]) for x in driven]), pa.int32()),
                pa.array(utc([t for x in driven for t in x[4]]), pa.int64()).cast(ms),
            ),
        }
    )


def _first_fix(fare: np.ndarray, t: np.ndarray, valid: np.ndarray, n: int) -> np.ndarray:
    """Return, per fare, the index of its earliest valid sample (0 where it has none)."""
    sel = np.flatnonzero(valid)
    order = sel[np.lexsort((t[sel], fare[sel]))]
    out = np.zeros(n, dtype=np.int64)
    out[fare[order][::-1]] = order[::-1]
    return out


def _last_fix(fare: np.ndarray, t: np.ndarray, chosen: np.ndarray, n: int) -> np.ndarray:
    """Return, per fare, the index of its latest ``chosen`` sample (0 where it has none)."""
    sel = np.flatnonzero(chosen)
    order = sel[np.lexsort((t[sel], fare[sel]))]
    out = np.zeros(n, dtype=np.int64)
    out[fare[order]] = order
    return out


def _clip(grid: Grid, lon: np.ndarray, lat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return (
        np.clip(lon, grid.min_lon, grid.max_lon),
        np.clip(lat, grid.min_lat, grid.max_lat),
    )
