"""``cabbie serve --live``: fleet fixes in (``POST /fixes``), the live state out (``GET /live``).

:class:`LiveService` owns the live state (:class:`cabbie.live.state.LiveState`) and its journal
(RUN/live/, :mod:`cabbie.live.journal`): a batch is journalled (durably) before it is applied
and answered after, one batch at a time (a lock: the state is applied in one order, the order
of the journal). A batch id already in the journal is not applied again: its first answer is
sent again, marked ``"duplicate_batch": true``. On start the journal is applied again, so a
restart or a SIGKILL resumes where the state stood.

Write endpoints need ``Authorization: Bearer <token>`` when the service has a token
(``--token`` or ``CABBIE_TOKEN``); ``cabbie serve`` refuses to listen beyond loopback with
``--live`` and no token. A batch holds at most ``MAX_FIXES`` fixes and ``limits.MAX_BODY_BYTES``
bytes (checked before it is parsed).
"""

from __future__ import annotations

import hmac
import threading
import time
from typing import Annotated, Any

import numpy as np
from fastapi import FastAPI, Request
from pydantic import BaseModel, ConfigDict, Field
from starlette.concurrency import run_in_threadpool

from cabbie.ingest.config import IngestConfig
from cabbie.live.fixes import BatchError, FixBatch, from_arrow_ipc, from_json, from_parquet
from cabbie.live.journal import MAX_BATCH_ID, Journal
from cabbie.live.state import LiveState
from cabbie.live.view import VIEW_NAME, view_arrays, write_view
from cabbie.serve.limits import RequestError, content_type, parse, read_body
from cabbie.serve.now import REFRESH_S, Now
from cabbie.serve.service import Service

#: The most fixes one ``POST /fixes`` may hold.
MAX_FIXES = 100_000
ARROW_TYPES = ("application/vnd.apache.arrow.stream", "application/vnd.apache.arrow.file")
PARQUET_TYPES = ("application/vnd.apache.parquet", "application/x-parquet")
#: The GIL switch interval of ``serve --live`` (Python's default: 5 ms; see cli.serve).
SWITCH_INTERVAL_S = 0.0005
#: The most batch answers kept for retries (the oldest forgotten first).
MAX_ANSWERS = 20_000
#: Batches between two snapshots of the live state (RUN/live/snapshot.npz).
SNAPSHOT_EVERY = 500
#: The environment variable holding the write token when ``--token`` is not given.
TOKEN_ENV = "CABBIE_TOKEN"


class Fix(BaseModel):
    """One fleet fix; a value missing (null) or out of range is a counted reject, not a 400."""

    model_config = ConfigDict(extra="forbid")

    vehicle: Annotated[str, Field(max_length=100)] | int | None = Field(examples=["taxi-17"])
    time: float | str | None = Field(
        description="UTC epoch seconds, or ISO-8601 with a zone", examples=[1773280800.0]
    )
    lon: float | None = Field(examples=[116.40])
    lat: float | None = Field(examples=[39.91])
    occupied: bool | None = None


class FixesRequest(BaseModel):
    """``POST /fixes`` as JSON: a batch with its id (a retried id is applied once)."""

    model_config = ConfigDict(extra="forbid")

    batch_id: str = Field(min_length=1, max_length=MAX_BATCH_ID)
    fixes: list[Fix] = Field(max_length=MAX_FIXES)


class FixesAnswer(BaseModel):
    """What became of a batch: its fixes accepted (pending: counted kept or rejected when they
    settle) or rejected at once by reason; the state's totals after it."""

    batch_id: str
    duplicate_batch: bool
    received: int
    accepted: int
    rejected: dict[str, int]
    watermark: float | None
    applied_ms: float
    totals: dict[str, Any]


class BatchLog:
    """What a live service does with a batch of fixes, grid or roads: journalled before it is
    applied, applied once per batch id, answered after, its answer kept for retries, a snapshot
    every ``snapshot_every`` batches. A subclass sets ``state``, ``journal``, ``answers``,
    ``lock`` and ``snapshot_every``, calls ``_resume`` once they are set and says in
    ``_after_batch`` what follows each batch."""

    state: Any  # LiveState or LiveRoads: apply, summary, to_arrays, batches
    journal: Journal
    answers: dict[str, dict[str, Any]]
    lock: threading.Lock
    snapshot_every: int
    last_batch_wall: float | None = None
    last_applied_ms: float | None = None

    def _resume(self) -> None:
        """Apply the journal's entries after the snapshot the state was read from."""
        self.resumed = {"snapshot_batches": self.state.batches, "journal_batches": 0}
        for batch_id, batch, received_at in self.journal.entries():
            self._answered(batch_id, self._apply(batch_id, batch, received_at))
            self.resumed["journal_batches"] += 1

    def _after_batch(self) -> None:
        """What follows a batch newly applied, under the lock (the routes' snapshot)."""

    def _answered(self, batch_id: str, answer: dict[str, Any]) -> None:
        """Keep a batch's answer for its retries: the last ``MAX_ANSWERS`` batches' (memory
        and the snapshot stay bounded; a batch retried after that many newer ones is applied
        again)."""
        self.answers[batch_id] = answer
        while len(self.answers) > MAX_ANSWERS:
            del self.answers[next(iter(self.answers))]

    def _apply(self, batch_id: str, batch: FixBatch, received_at: float) -> dict[str, Any]:
        t = time.perf_counter()
        out = self.state.apply(batch, received_at)
        return {"batch_id": batch_id, **out, "applied_ms": (time.perf_counter() - t) * 1e3}

    def post(self, batch_id: str, batch: FixBatch) -> dict[str, Any]:
        """Journal and apply one batch (once per id); return its answer."""
        with self.lock:
            if batch_id in self.answers:
                first = self.answers[batch_id]
                return {**first, "duplicate_batch": True, "totals": self.state.summary()}
            received_at = time.time()
            self.journal.append(batch_id, batch, received_at)
            answer = self._apply(batch_id, batch, received_at)
            self._answered(batch_id, answer)
            self.last_batch_wall = time.time()
            self.last_applied_ms = answer["applied_ms"]
            self._after_batch()
            if self.journal.next - 1 - self.journal.held >= self.snapshot_every:
                self.journal.write_snapshot(self.state.to_arrays(), self.answers)
            return {**answer, "duplicate_batch": False, "totals": self.state.summary()}


class LiveService(BatchLog):
    """The live state of a served run, its journal, and the routes of ``now``."""

    def __init__(
        self,
        service: Service,
        *,
        token: str | None = None,
        snapshot_every: int = SNAPSHOT_EVERY,
        publish: bool = False,
    ) -> None:
        self.service = service
        cfg = IngestConfig.from_dict(service.run.read_manifest()["config"])
        self.journal = Journal(service.run.root / "live")
        self.snapshot_every = snapshot_every
        snap = self.journal.read_snapshot()
        if snap is None:
            self.state = LiveState(service.grid, cfg)
            self.answers: dict[str, dict[str, Any]] = {}
        else:
            self.state = LiveState.from_arrays(service.grid, cfg, snap[0])
            self.answers = snap[1]
        self.lock = threading.Lock()
        self.token = token
        self._resume()
        self.now = Now(service, self.state)
        self.now.refresh()
        # With route workers (``serve.workers``): the knowledge routes read, published to
        # RUN/live/view.npz after each routes' snapshot this process makes.
        self.view_path = self.journal.root / VIEW_NAME if publish else None
        self.generation = 0
        self.published: tuple[int, float] = (-1, 0.0)  # (batches, wall time) of the last
        if publish:
            self.publish()

    def _after_batch(self) -> None:
        if self.now.refresh():  # the routes' snapshot, made here: no route waits for it
            self.publish()

    def publish(self) -> None:
        """Write what routes read of the state to RUN/live/view.npz for the route workers
        (``live.view``; call with the lock held, or before the service answers)."""
        if self.view_path is None:
            return
        self.generation += 1
        arrays = view_arrays(self.state, self.now.published_forecasts(), self.generation)
        write_view(self.view_path, arrays)
        self.published = (self.state.batches, time.time())

    def publish_late(self, min_age_s: float = REFRESH_S) -> bool:
        """Publish the batches that came after the last view once it is ``min_age_s`` old
        (batches are published at most that often: the last ones of a burst wait here);
        return whether it did."""
        if self.view_path is None:
            return False
        with self.lock:
            batches, when = self.published
            if batches == self.state.batches or time.time() - when < min_age_s:
                return False
            self.now.refresh(force=True)
            self.publish()
            return True

    def report(self) -> dict[str, Any]:
        """Return ``GET /live``: counts, rejects by reason, lag and coverage."""
        with self.lock:
            st = self.state
            summary = st.summary()
            now, clock = self.now.now()
            allowed = self.service.known.allowed
            out: dict[str, Any] = {
                **summary,
                "now": now.isoformat(),
                "clock": clock,
                "watermark": _iso(st.watermark, self.service),
                "lag": {
                    "since_last_batch_s": None
                    if self.last_batch_wall is None
                    else round(time.time() - self.last_batch_wall, 3),
                    "last_batch_applied_ms": self.last_applied_ms,
                    "pending_fixes": summary["pending"],
                },
                "coverage": None,
            }
            day = np.datetime64(now.date(), "D")
            if day in st.days():
                _, counts = st.day_maps(day)
                _, recent = st.recent_map()
                per_slot = (counts > 0) & allowed[None]
                n = max(int(allowed.sum()), 1)
                slot = int(self.service.maps.slot_of(float(now.hour * 3600 + now.minute * 60)))
                out["coverage"] = {
                    "day": str(day),
                    "slot": slot,
                    "this_slot": round(float(per_slot[slot].sum()) / n, 4),
                    "last_5_min": round(float(((recent > 0) & allowed).sum()) / n, 4),
                    "per_slot": [round(float(x) / n, 4) for x in per_slot.sum(axis=(1, 2, 3))],
                }
            return out


def _iso(t: float, service: Service) -> str | None:
    if not np.isfinite(t):
        return None
    return np.datetime_as_string(np.datetime64(int(t * 1e3), "ms"), unit="ms", timezone="UTC")


def check_token(request: Request, token: str | None) -> None:
    """RequestError 401 unless the request carries the service's bearer token (no token set:
    every request may write; ``cabbie serve`` allows that on loopback only)."""
    if token is None:
        return
    got = request.headers.get("authorization", "")
    scheme, _, value = got.partition(" ")
    if scheme.lower() != "bearer" or not hmac.compare_digest(value.strip(), token):
        raise RequestError(
            401, "authorization: a bearer token is needed", {"WWW-Authenticate": "Bearer"}
        )


async def read_fixes(request: Request) -> tuple[str, FixBatch]:
    """Return (batch id, fixes) of a ``POST /fixes`` body: JSON, Arrow IPC or Parquet (the id
    in the ``Batch-Id`` header or the ``batch_id`` query parameter for the last two)."""
    kind = content_type(request)
    if kind in ARROW_TYPES or kind in PARQUET_TYPES:
        batch_id = request.headers.get("batch-id") or request.query_params.get("batch_id", "")
        if not 0 < len(batch_id) <= MAX_BATCH_ID:
            raise RequestError(422, f"batch_id: give 1 to {MAX_BATCH_ID} characters (Batch-Id)")
        body = await read_body(request, ARROW_TYPES + PARQUET_TYPES)
        decode = from_arrow_ipc if kind in ARROW_TYPES else from_parquet
        try:
            batch = await run_in_threadpool(decode, body)
        except BatchError as exc:
            raise RequestError(400, str(exc)) from None
        if len(batch) > MAX_FIXES:
            raise RequestError(413, f"fixes: {len(batch):,} in one batch; at most {MAX_FIXES:,}")
        return batch_id, batch
    req = await parse(request, FixesRequest, items="fixes")
    return req.batch_id, from_json([f.model_dump() for f in req.fixes])


def add_live_routes(app: FastAPI, live: LiveService, errors: dict[int | str, Any]) -> None:
    """Add ``POST /fixes`` and ``GET /live`` to the app."""
    auth: dict[int | str, Any] = {401: {**errors[422], "description": "no or a wrong token"}}

    @app.post("/fixes", response_model=FixesAnswer, responses=errors | auth)
    async def fixes(request: Request) -> dict[str, Any]:
        """Apply a batch of fleet fixes (JSON ``{"batch_id", "fixes": [...]}``, or Arrow IPC /
        Parquet with a ``Batch-Id`` header); a retried batch id is applied once."""
        check_token(request, live.token)
        batch_id, batch = await read_fixes(request)
        return await run_in_threadpool(live.post, batch_id, batch)

    @app.get("/live")
    def live_report() -> dict[str, Any]:
        """Return the live state: fixes received, kept, rejected by reason, pending; trips and
        moves; the clock, lag and coverage of the current slot and of the last 5 minutes."""
        return live.report()


__all__ = [
    "MAX_ANSWERS",
    "MAX_FIXES",
    "SNAPSHOT_EVERY",
    "SWITCH_INTERVAL_S",
    "TOKEN_ENV",
    "FixesRequest",
    "LiveService",
    "add_live_routes",
]
