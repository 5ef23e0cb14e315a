"""What a route worker of ``cabbie serve --live --workers N`` adds to the app (``serve.workers``).

- :class:`ViewWatcher`: a thread that reads RUN/live/view.npz again whenever it changes
  (:mod:`cabbie.live.view`) and hands it to the worker's :class:`~cabbie.serve.now.Now`
  (``Now.use``), which makes the live day's snapshot from it as the ingest process did.
- :class:`IngestLink` and ``add_forwarded_routes``: ``POST /fixes`` (token, body size and type
  checked here first) and ``GET /live`` sent to the ingest process over its Unix socket as they
  came, one connection each, and its answer sent back as it is; 503 with Retry-After while the
  ingest process is not there (it is being started again) or stopped holding the request.
"""

from __future__ import annotations

import asyncio
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request
from fastapi.responses import Response

from cabbie.errors import CabbieError, shorten
from cabbie.ingest.config import IngestConfig
from cabbie.live.view import ViewError, read_view, view_stamp
from cabbie.serve.limits import RequestError, read_body
from cabbie.serve.live import ARROW_TYPES, PARQUET_TYPES, FixesAnswer, check_token
from cabbie.serve.now import Now

#: How often a route worker looks for a new view (seconds).
POLL_S = 0.02
#: The longest a forwarded request waits for the ingest process's answer.
FORWARD_TIMEOUT_S = 300.0
#: The ingest process's answer to a forwarded request is read up to this size.
MAX_ANSWER_BYTES = 64 * 2**20
#: Restarts of one process within ``RESTART_WINDOW_S`` before the supervisor gives up.
MAX_RESTARTS = 5
RESTART_WINDOW_S = 60.0
#: Request headers a forwarded request keeps (the body's type, the batch id, the token).
FORWARDED = ("content-type", "batch-id", "authorization")
#: Answer headers sent back from the ingest process.
ANSWERED = ("content-type", "www-authenticate", "retry-after")


class ViewWatcher:
    """Reads RUN/live/view.npz again whenever it changes and hands it to a Now (a thread)."""

    def __init__(self, path: Path, now: Now, cfg: IngestConfig) -> None:
        self.path, self.now, self.cfg = path, now, cfg
        self.stamp: Any = None
        self.generation = 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="view-watcher", daemon=True)

    def poll(self) -> bool:
        """Read the view if it changed since the last read; return whether it did."""
        stamp = view_stamp(self.path)
        if stamp is None or stamp == self.stamp:
            return False
        try:
            view = read_view(self.path, self.now.service.grid, self.cfg)
        except ViewError as exc:
            print(f"cabbie serve: {shorten(str(exc), 300)}; the last view is kept", file=sys.stderr)
            self.stamp = stamp
            return False
        self.now.use(view.state, view.forecasts)
        self.stamp, self.generation = stamp, view.generation
        return True

    def wait_first(self, alive: Callable[[], bool] = lambda: True) -> None:
        """Block until a first view has been read."""
        while not self.poll():
            if not alive():
                raise CabbieError(f"{self.path}: no live view published")
            time.sleep(POLL_S)

    def start(self) -> None:
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.wait(POLL_S):
            self.poll()


class IngestLink:
    """Forwards a request to the ingest process over its Unix socket (one connection each)."""

    def __init__(self, address: str, token: str | None) -> None:
        self.address, self.token = address, token

    async def forward(
        self, method: str, target: str, headers: dict[str, str], body: bytes
    ) -> Response:
        what = f"{method} {target.split('?')[0]}"
        try:
            reader, writer = await asyncio.wait_for(
                asyncio.open_unix_connection(self.address, limit=MAX_ANSWER_BYTES), 10
            )
        except (OSError, TimeoutError):
            raise RequestError(
                503,
                f"{what}: the live ingest is starting again; send it again",
                {"Retry-After": "1"},
            ) from None
        try:
            head = [f"{method} {target} HTTP/1.1", "Host: ingest", "Connection: close"]
            head += [f"{k}: {v}" for k, v in headers.items()]
            head.append(f"Content-Length: {len(body)}")
            writer.write(("\r\n".join(head) + "\r\n\r\n").encode("latin-1") + body)
            await writer.drain()
            answer = await asyncio.wait_for(reader.read(MAX_ANSWER_BYTES), FORWARD_TIMEOUT_S)
            while True:
                more = await asyncio.wait_for(reader.read(MAX_ANSWER_BYTES), FORWARD_TIMEOUT_S)
                if not more:
                    break
                answer += more
        except (OSError, TimeoutError):
            answer = b""
        finally:
            writer.close()
        status, out_headers, content = _parse_answer(answer)
        if status == 0:  # the ingest process stopped while it held the request
            raise RequestError(
                503, f"{what}: the live ingest stopped; send it again", {"Retry-After": "1"}
            )
        return Response(content, status_code=status, headers=out_headers)


def _parse_answer(data: bytes) -> tuple[int, dict[str, str], bytes]:
    """Return (status, the headers sent back, body) of an HTTP/1.1 answer read to its end;
    status 0 if it is not a whole one."""
    head, sep, rest = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    parts = lines[0].split(" ", 2)
    if not sep or len(parts) < 2 or not parts[1].isdigit():
        return 0, {}, b""
    headers, length = {}, None
    for line in lines[1:]:
        name, _, value = line.partition(":")
        key = name.strip().lower()
        if key == "content-length" and value.strip().isdigit():
            length = int(value)
        elif key in ANSWERED:
            headers[key] = value.strip()
    if length is None or len(rest) < length:
        return 0, {}, b""
    return int(parts[1]), headers, rest[:length]


def add_forwarded_routes(app: FastAPI, link: IngestLink, errors: dict[int | str, Any]) -> None:
    """Add ``POST /fixes`` and ``GET /live``, answered by the ingest process."""
    auth: dict[int | str, Any] = {401: {**errors[422], "description": "no or a wrong token"}}
    busy: dict[int | str, Any] = {503: {**errors[422], "description": "the ingest restarts"}}

    @app.post("/fixes", response_model=FixesAnswer, responses=errors | auth | busy)
    async def fixes(request: Request) -> Response:
        """Apply a batch of fleet fixes (JSON ``{"batch_id", "fixes": [...]}``, or Arrow IPC /
        Parquet with a ``Batch-Id`` header); a retried batch id is applied once."""
        check_token(request, link.token)
        body = await read_body(request, ARROW_TYPES + PARQUET_TYPES)
        headers = {k: v for k in FORWARDED if (v := request.headers.get(k)) is not None}
        target = "/fixes" + (f"?{request.url.query}" if request.url.query else "")
        return await link.forward("POST", target, headers, body)

    @app.get("/live")
    async def live_report() -> Response:
        """Return the live state: fixes received, kept, rejected by reason, pending; trips and
        moves; the clock, lag and coverage of the current slot and of the last 5 minutes."""
        return await link.forward("GET", "/live", {}, b"")


__all__ = ["FORWARD_TIMEOUT_S", "POLL_S", "IngestLink", "ViewWatcher", "add_forwarded_routes"]
