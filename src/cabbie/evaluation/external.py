"""``cabbie evaluate --test-input``: score RUN's trained routers on trips of other fixes.

The fixes (other vehicles, e.g. held-out cabs) are ingested with RUN's own settings (its format
unless told otherwise, time zone, hours, days, holidays, cleaning settings and exactly its grid)
into RUN/external/<name>/, a run of its own: points, rejects, trips, moves, demos and maps. Its
maps are not used: every router plans, and every route is timed, on RUN's maps and forecasts,
so nothing of RUN is read differently or written. The test cases and demonstrations are the
external trips on RUN's test days, or on every day of RUN's maps when its VINs were trained
on a split by vehicles (then every external vehicle is unseen). Trips on days RUN holds no
maps for have no forecast and no map to be timed on: they are counted in the report and left
out. The report goes to RUN/external/<name>/report/, in the layout of RUN/report/.

On roads (``--network roads``) the external trips are also matched onto RUN's road network with
RUN's matching settings (``match_external``: RUN/roads/{nodes,edges}.parquet copied, the UBODT
linked, then ``cabbie match``'s own ``run_match``); the report goes to
RUN/external/<name>/roads/report/.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
from pathlib import Path
from typing import Any

from cabbie.grid import Grid
from cabbie.ingest.config import IngestConfig
from cabbie.ingest.job import IngestRequest, run_ingest
from cabbie.maps import TrafficMaps
from cabbie.progress import Progress
from cabbie.roads.job import run_match
from cabbie.roads.matching import MatchConfig
from cabbie.run import STAGE, Run, RunError, read_json, read_parquet
from cabbie.vin.demos import run_roles


def external_name(path: Path) -> str:
    """Return the default name of an external input: its file or directory name, sanitised."""
    stem = path.name
    for suffix in (".gz", ".tar", ".tgz", ".zip", ".parquet", ".csv", ".txt"):
        stem = stem.removesuffix(suffix)
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", stem).strip(".-") or "external"


def ingest_external(
    run: Run,
    path: Path,
    *,
    name: str | None = None,
    fmt: str | None = None,
    glob: bool = False,
    progress: Progress | None = None,
) -> Run:
    """Ingest the fixes at ``path`` with RUN's settings into RUN/external/<name>; return that run.

    Resumes like any ingest (a stage is kept only when its fingerprint matches).
    """
    manifest = run.read_manifest()
    grid = Grid.from_dict(manifest["grid"])
    req = IngestRequest(
        fmt=fmt or manifest["format"],
        input=path,
        out=run.external_dir(name or external_name(path)),
        bbox=",".join(repr(v) for v in (grid.min_lon, grid.min_lat, grid.max_lon, grid.max_lat)),
        size=f"{grid.rows}x{grid.cols}",
        columns=manifest.get("columns") or {},
        cfg=IngestConfig.from_dict(manifest["config"]),
        glob=glob,
    )
    if req.out.resolve() == run.root.resolve():
        raise RunError(f"{req.out}: an external input cannot be written over its run")
    run_ingest(req, progress=progress)
    ext = Run(req.out)
    if TrafficMaps.load(ext.ttm).grid != grid:  # pragma: no cover - the request pins the grid
        raise RunError(f"{ext.ttm}: grid differs from {run.ttm}'s")
    return ext


def external_days(run: Run, ext: Run) -> dict[str, int]:
    """Return how many external trips fall on RUN's test days, other days of RUN's maps, and
    days RUN has no maps for (left out)."""
    maps = TrafficMaps.load(run.ttm)
    trips = read_parquet(ext.trips, ["trip_id", "vehicle_id", "day"])
    pos = maps.day_positions(trips["day"])
    role = run_roles(run, maps, trips, "days").trip
    return {
        "trips": len(pos),
        "on_test_days": int((role == "test").sum()),
        "on_other_days_of_the_run": int(((pos >= 0) & (role != "test")).sum()),
        "on_days_without_maps": int((pos < 0).sum()),
    }


def match_external(run: Run, ext: Run, *, progress: Progress | None = None) -> dict[str, Any]:
    """Match ``ext``'s trips onto RUN's road network with the settings RUN was matched with;
    return the match summary (resumes and skips like ``cabbie match``)."""
    settings = run.read_manifest().get("roads", {}).get("match", {}).get("settings")
    if settings is None or not run.traversals.is_file():
        raise RunError(f"{run.root}: not matched onto roads; run `cabbie match --run {run.root}`")
    for src, dst in ((run.road_nodes, ext.road_nodes), (run.road_edges, ext.road_edges)):
        if not dst.is_file() or dst.read_bytes() != src.read_bytes():
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, dst)
    cache = ext.match_dir / "ubodt"  # the network's shortest-path table: built once, for RUN
    cache.mkdir(parents=True, exist_ok=True)
    for f in (run.match_dir / "ubodt").glob("*"):
        if f.is_file() and not (cache / f.name).exists():
            with contextlib.suppress(OSError):  # another file system: fastmm builds its own
                os.link(f, cache / f.name)
    try:
        cfg = MatchConfig(**settings)
    except TypeError as exc:
        raise RunError(f"{run.manifest}: match settings {settings} unreadable ({exc})") from None
    run_match(ext.root, cfg, progress=progress)
    return match_summary(ext)


def match_summary(ext: Run) -> dict[str, Any]:
    """Return the summary of ``ext``'s finished match stage (its stage.json: a re-ingest
    rewrites the manifest, the stage's own record stays)."""
    return read_json(ext.match_dir / STAGE, ("trips", "trips_by_status"), made_by="cabbie match")
