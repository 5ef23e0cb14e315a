"""``cabbie replay``: a recorded day's fixes posted to a live service in accelerated time.

The fixes of one local day are sent in time order, as a fleet would send them: every
``every_s`` seconds of wall time one batch (Arrow IPC) of the fixes of the next ``speed *
every_s`` seconds of the day, with a batch id made of the day and the batch's number, so a
batch whose answer was lost is sent again with the same id and applied once. A refused
connection or a 5xx is retried (the service may be restarting); a 4xx stops the replay with
the service's message.
"""

from __future__ import annotations

import json
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass, replace
from datetime import date
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from cabbie.errors import CabbieError
from cabbie.live.fixes import FixBatch, arrow_ipc, from_table
from cabbie.progress import Progress
from cabbie.run import Run
from cabbie.timezone import utc_offsets

#: (body, headers) -> (status, answer); raises OSError where the service cannot be reached.
Post = Callable[[bytes, dict[str, str]], tuple[int, dict[str, Any]]]
#: The columns of a run's fixes, as the ingest named them, renamed to a batch's.
_RENAME = {"vehicle_id": "vehicle", "ts": "time"}


class ReplayError(CabbieError):
    """The service refused a batch (4xx), or could not be reached for too long."""


def recorded_fixes(run: Run) -> tuple[FixBatch, str]:
    """Return the run's recorded fixes and where they come from: the built-in city's raw GPS
    (RUN/input/fixes.parquet) where the run has it, else its kept fixes (points.parquet)."""
    raw = run.root / "input" / "fixes.parquet"
    path = raw if raw.exists() else run.points
    if not path.exists():
        raise ReplayError(f"--run {run.root}: no fixes to replay (no {raw.name}, no points)")
    table = pq.read_table(path, columns=["vehicle_id", "ts", "lon", "lat", "occupied"])
    table = table.rename_columns([_RENAME.get(c, c) for c in table.column_names])
    if table.schema.field("vehicle").type != "string":
        table = table.set_column(0, "vehicle", table.column("vehicle").cast("string"))
    return from_table(table, str(path)), str(path)


def day_fixes(fixes: FixBatch, day: date, tz: str) -> FixBatch:
    """Return the fixes of one local day, in time order (stable: ties keep their order)."""
    local = np.floor((fixes.t + utc_offsets(fixes.t, tz)) / 86400).astype("datetime64[D]")
    sel = np.flatnonzero(local == np.datetime64(day, "D"))
    sel = sel[np.argsort(fixes.t[sel], kind="stable")]
    return take(fixes, sel)


def take(b: FixBatch, rows: np.ndarray) -> FixBatch:
    return replace(
        b,
        vehicle=b.vehicle[rows],
        t=b.t[rows],
        lon=b.lon[rows],
        lat=b.lat[rows],
        occupied=b.occupied[rows],
    )


def http_post(url: str, token: str | None = None, timeout_s: float = 60.0) -> Post:
    """Return a Post to ``url`` (…/fixes) over HTTP (the standard library's client)."""

    def post(body: bytes, headers: dict[str, str]) -> tuple[int, dict[str, Any]]:
        h = dict(headers)
        if token:
            h["Authorization"] = f"Bearer {token}"
        req = urllib.request.Request(url, data=body, headers=h, method="POST")
        try:
            with urllib.request.urlopen(req, timeout=timeout_s) as r:
                return r.status, json.loads(r.read())
        except urllib.error.HTTPError as exc:
            try:
                answer = json.loads(exc.read())
            except ValueError:
                answer = {"message": exc.reason}
            return exc.code, answer

    return post


@dataclass(frozen=True)
class Replayed:
    """What a replay sent and what the service answered last."""

    batches: int
    fixes: int
    retries: int
    wall_s: float
    last: dict[str, Any]


def replay(
    fixes: FixBatch,
    post: Post,
    *,
    day: date,
    speed: float = 60.0,
    every_s: float = 1.0,
    give_up_s: float = 120.0,
    progress: Progress | None = None,
) -> Replayed:
    """Post ``fixes`` (one day's, in time order) in batches of ``speed * every_s`` seconds of
    the day, one every ``every_s`` s of wall time (``speed`` 0: as fast as the service takes
    them); return what was sent. ReplayError on a 4xx or after ``give_up_s`` unreachable."""
    if not len(fixes):
        raise ReplayError(f"--day {day}: no fixes on that day")
    step = (speed if speed > 0 else 60.0) * every_s
    t0 = float(fixes.t[0])
    edges = np.arange(t0, float(fixes.t[-1]) + step, step)
    cuts = [*np.searchsorted(fixes.t, edges, side="left").tolist(), len(fixes)]
    start, retries = time.monotonic(), 0
    last: dict[str, Any] = {}
    n = len(cuts) - 1
    for k in range(n):
        a, z = cuts[k], cuts[k + 1]
        if z <= a:
            continue
        if speed > 0:
            time.sleep(max(0.0, start + k * every_s - time.monotonic()))
        body = arrow_ipc(take(fixes, np.arange(a, z)))
        headers = {
            "Content-Type": "application/vnd.apache.arrow.stream",
            "Batch-Id": f"replay-{day}-{k:06d}",
        }
        last, r = _send(post, body, headers, give_up_s)
        retries += r
        if progress:
            progress("replay", k + 1, n)
    return Replayed(n, len(fixes), retries, time.monotonic() - start, last)


def _send(
    post: Post, body: bytes, headers: dict[str, str], give_up_s: float
) -> tuple[dict[str, Any], int]:
    first, retries, wait = time.monotonic(), 0, 0.1
    while True:
        try:
            status, answer = post(body, headers)
        except OSError as exc:
            status, answer = 0, {"message": str(exc)}
        if 200 <= status < 300:
            return answer, retries
        if 400 <= status < 500:
            raise ReplayError(f"batch {headers['Batch-Id']}: {status} {answer.get('message')}")
        if time.monotonic() - first > give_up_s:
            raise ReplayError(
                f"batch {headers['Batch-Id']}: no answer for {give_up_s:g} s "
                f"({status or 'unreachable'}: {answer.get('message')})"
            )
        retries += 1
        time.sleep(wait)
        wait = min(wait * 2, 2.0)


def default_url(url: str) -> str:
    """Return ``url`` ending in /fixes (a base URL gets it added)."""
    return url if url.rstrip("/").endswith("/fixes") else url.rstrip("/") + "/fixes"


__all__ = [
    "Post",
    "ReplayError",
    "Replayed",
    "day_fixes",
    "default_url",
    "http_post",
    "recorded_fixes",
    "replay",
]
