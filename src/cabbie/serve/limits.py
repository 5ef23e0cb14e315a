"""What one request may cost the route service: body size, read time, batches in flight.

- A body is read here, not by FastAPI: at most ``MAX_BODY_BYTES`` (413), within
  ``READ_TIMEOUT_S`` (408), as JSON (415 for another Content-Type); one larger than
  ``INLINE_PARSE_BYTES`` is parsed and validated on a worker thread, so a 10,000-pair batch
  never stalls the event loop (and with it ``/health`` and every other request).
- ``Admission``: at most ``ACTIVE_PAIRS`` batch pairs are planned at once; batches beyond that
  wait (in arrival order, at most ``QUEUED_PAIRS`` pairs, at most ``QUEUE_WAIT_S``), and one that
  finds the queue full, or waits too long, gets 503 with ``Retry-After``. With the service's
  chunked planning (``service.PLAN_CHUNK``) the memory of the batches is bounded by
  ``ACTIVE_PAIRS``, whatever the clients send.
- No error message quotes more than ``errors.MAX_ECHO`` characters of what it was sent.
- A large answer is encoded ``ENCODE_CHUNK`` elements of its list at a time (``encode_json``),
  so the worker thread lets go of the GIL between them.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import functools
import itertools
import json
import re
from collections.abc import AsyncIterator, Iterable
from typing import Any, TypeVar

from fastapi import Request
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, TypeAdapter, ValidationError
from starlette.concurrency import run_in_threadpool

from cabbie.errors import CabbieError, shorten

#: The largest request body read (a 10,000-pair batch with a departure per pair is ~2 MB).
MAX_BODY_BYTES = 8 * 2**20
#: The longest a client may take to send its body.
READ_TIMEOUT_S = 10.0
#: Bodies up to this size are parsed on the event loop (a /route: well under a millisecond).
INLINE_PARSE_BYTES = 64 * 2**10
#: Elements of a batch validated in one pydantic call (one call holds the GIL throughout).
VALIDATE_CHUNK = 250
#: Batch pairs planned at once (one full batch, or several smaller ones).
ACTIVE_PAIRS = 10_000
#: Batch pairs that may wait for their turn (three full batches).
QUEUED_PAIRS = 30_000
#: The longest a batch waits for its turn before it gets 503.
QUEUE_WAIT_S = 60.0
#: What Retry-After says (seconds): about one full batch's planning.
RETRY_AFTER_S = 2
#: Elements of an answer's list encoded in one json.dumps call (one call holds the GIL).
ENCODE_CHUNK = 250
#: Content types read as JSON (a missing one is taken as JSON, as FastAPI does).
JSON_TYPES = ("", "application/json")

M = TypeVar("M", bound=BaseModel)


class RequestError(CabbieError):
    """A request refused before its fields are read: too large, too slow, not JSON, or the
    service too busy; ``status`` is its HTTP status, ``headers`` what the answer adds."""

    def __init__(self, status: int, message: str, headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.headers = headers or {}


async def read_body(request: Request, types: tuple[str, ...] = ()) -> bytes:
    """Return the request's body; RequestError 415 (not JSON, nor one of ``types``), 413 (too
    large, declared or sent) or 408 (not sent within ``READ_TIMEOUT_S``)."""
    kind = content_type(request)
    if kind not in JSON_TYPES and not kind.endswith("+json") and kind not in types:
        wanted = ", ".join(("application/json", *types))
        raise RequestError(415, f"body: Content-Type {shorten(kind)!r}; send {wanted}")
    declared = request.headers.get("content-length", "")
    if declared.isascii() and declared.isdigit() and int(declared) > MAX_BODY_BYTES:
        raise RequestError(413, f"body: {int(declared):,} bytes; at most {MAX_BODY_BYTES:,}")
    chunks, size = [], 0
    try:
        async with asyncio.timeout(READ_TIMEOUT_S):
            async for chunk in request.stream():
                size += len(chunk)
                if size > MAX_BODY_BYTES:
                    raise RequestError(413, f"body: more than {MAX_BODY_BYTES:,} bytes")
                chunks.append(chunk)
    except TimeoutError:
        raise RequestError(408, f"body: not sent within {READ_TIMEOUT_S:g} s") from None
    return b"".join(chunks)


def content_type(request: Request) -> str:
    """Return the request's media type, lower case, without its parameters."""
    return request.headers.get("content-type", "").split(";")[0].strip().lower()


async def parse(request: Request, model: type[M], items: str | None = None) -> M:
    """Return the body read and validated as ``model`` (on a worker thread when it is large;
    its list field ``items`` validated ``VALIDATE_CHUNK`` elements at a time, so the thread
    lets go of the GIL between them); pydantic's ValidationError, or FastAPI's
    RequestValidationError, if it is not one (the app answers both alike)."""
    body = await read_body(request)
    if len(body) <= INLINE_PARSE_BYTES:
        return model.model_validate_json(body)
    if items is None:
        return await run_in_threadpool(model.model_validate_json, body)
    return await run_in_threadpool(_validate_in_chunks, model, body, items)


def _validate_in_chunks(model: type[M], body: bytes, items: str) -> M:
    """Validate ``body`` as ``model``, its list ``items`` in chunks: one pydantic call over
    10,000 pairs holds the GIL for a few hundred milliseconds, and with it the event loop."""
    try:
        data = loads_in_pieces(body.decode("utf-8"), items)
    except ValueError:  # malformed (or not UTF-8): pydantic's own error names where
        return model.model_validate_json(body)
    values = data.get(items) if isinstance(data, dict) else None
    field = model.model_fields[items]
    limit = min((m.max_length for m in field.metadata if hasattr(m, "max_length")), default=None)
    if not isinstance(values, list) or (limit is not None and len(values) > limit):
        return model.model_validate_json(body)  # the limit or the shape is its own error
    adapter = _adapter(model, items)  # list[Pair]
    done: list[Any] = []
    for a in range(0, len(values), VALIDATE_CHUNK):
        try:
            done += adapter.validate_python(values[a : a + VALIDATE_CHUNK])
        except ValidationError as exc:
            errors: list[dict[str, Any]] = [dict(e) for e in exc.errors(include_url=False)]
            for e in errors:  # the place in the chunk -> the place in the batch
                i, *rest = e["loc"]
                e["loc"] = ("body", items, a + int(i), *rest)
            raise RequestValidationError(errors) from None
    return model.model_validate({**data, items: done})


def encode_json(
    head: dict[str, Any], items: str, values: Iterable[Any], chunk: int = ENCODE_CHUNK
) -> bytes:
    """Return ``{**head, items: list(values)}`` encoded as Starlette's JSONResponse encodes it
    (the same bytes), ``values`` taken and encoded ``chunk`` at a time: one json.dumps over a
    10,000-route answer holds the GIL for 30-70 ms, and with it the event loop."""
    if items in head:
        raise ValueError(f"{items!r} is in the answer's head")
    start = _dumps(head)[:-1]  # without its "}"
    parts = [start + ("," if len(start) > 1 else "") + _dumps(items) + ":["]
    it = iter(values)
    while piece := list(itertools.islice(it, chunk)):
        parts.append(("," if len(parts) > 1 else "") + _dumps(piece)[1:-1])
    return ("".join(parts) + "]}").encode("utf-8")


_dumps = functools.partial(
    json.dumps, ensure_ascii=False, allow_nan=False, indent=None, separators=(",", ":")
)


def loads_in_pieces(text: str, items: str) -> Any:
    """Return ``json.loads(text)``, the list ``items`` of its top-level object decoded one
    element per call (ValueError, as json.loads, if it is not JSON): one json.loads of a
    10,000-pair batch holds the GIL for 30-40 ms, one element's call a few microseconds."""
    i = _space(text, 0)
    if text[i : i + 1] != "{":
        return json.loads(text)
    out: dict[str, Any] = {}
    try:
        i = _space(text, i + 1)
        while text[i] != "}":
            if text[i] != '"':
                _fail(text, i)
            key, i = _DECODER.raw_decode(text, i)
            i = _expect(text, _space(text, i), ":")
            if key == items and text[i] == "[":
                out[key], i = _array(text, i)
            else:
                out[key], i = _DECODER.raw_decode(text, i)
            i = _space(text, i)
            if text[i] != "}":
                i = _expect(text, i, ",")
                if text[i] == "}":
                    _fail(text, i)  # no trailing comma
    except IndexError:
        raise json.JSONDecodeError("Expecting '}'", text, len(text)) from None
    if _space(text, i + 1) != len(text):
        _fail(text, _space(text, i + 1), "Extra data")
    return out


def _array(text: str, i: int) -> tuple[list[Any], int]:
    """Return the array at ``text[i] == "["`` and the index after it, element by element."""
    values: list[Any] = []
    i = _space(text, i + 1)
    while text[i] != "]":
        value, i = _DECODER.raw_decode(text, i)
        values.append(value)
        i = _space(text, i)
        if text[i] != "]":
            i = _expect(text, i, ",")
            if text[i] == "]":
                _fail(text, i, "Expecting value")  # no trailing comma
    return values, i + 1


def _space(text: str, i: int) -> int:
    """Return the index of the first character at or after ``i`` that is not JSON whitespace."""
    return _SPACE.match(text, i).end()  # type: ignore[union-attr]


def _expect(text: str, i: int, char: str) -> int:
    """Return the index after ``char`` at ``text[i]`` and its whitespace; JSONDecodeError if
    another character is there."""
    if text[i] != char:
        _fail(text, i, f"Expecting {char!r} delimiter")
    return _space(text, i + 1)


def _fail(text: str, i: int, why: str = "Expecting property name") -> Any:
    raise json.JSONDecodeError(why, text, i)


_DECODER = json.JSONDecoder()
_SPACE = re.compile(r"[ \t\n\r]*")


def validation_errors(exc: ValidationError) -> list[dict[str, Any]]:
    """Return pydantic's errors with the place ("body", ...) FastAPI gives them."""
    return [{**e, "loc": ("body", *e["loc"])} for e in exc.errors(include_url=False)]


@functools.cache
def _adapter(model: type[BaseModel], items: str) -> TypeAdapter[Any]:
    return TypeAdapter(model.model_fields[items].annotation)  # type: ignore[arg-type]


class Admission:
    """Batches in flight, counted in pairs (event-loop state: no lock needed)."""

    def __init__(
        self, active: int = ACTIVE_PAIRS, queued: int = QUEUED_PAIRS, wait_s: float = QUEUE_WAIT_S
    ) -> None:
        self.active_cap, self.queued_cap, self.wait_s = active, queued, wait_s
        self.active = 0  # pairs being planned
        self.waiting: collections.deque[tuple[int, asyncio.Future[None]]] = collections.deque()

    @property
    def queued(self) -> int:
        """Return the pairs waiting for their turn."""
        return sum(n for n, _ in self.waiting)

    def _busy(self, why: str) -> RequestError:
        return RequestError(
            503,
            f"busy: {why}; retry in {RETRY_AFTER_S} s",
            {"Retry-After": str(RETRY_AFTER_S)},
        )

    def _fits(self, n: int) -> bool:
        return self.active == 0 or self.active + n <= self.active_cap

    def _wake(self) -> None:
        """Let the batches at the head of the queue in, as long as they fit (arrival order)."""
        while self.waiting and self._fits(self.waiting[0][0]):
            n, fut = self.waiting.popleft()
            if not fut.done():
                self.active += n
                fut.set_result(None)

    @contextlib.asynccontextmanager
    async def admit(self, n: int) -> AsyncIterator[None]:
        """Hold ``n`` pairs while the block plans them: at once if they fit, else after
        waiting their turn; RequestError 503 if the queue is full or the wait too long."""
        if not self.waiting and self._fits(n):
            self.active += n
        else:
            if self.queued + n > self.queued_cap:
                raise self._busy(f"{self.active:,} pairs planning, {self.queued:,} waiting")
            fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
            entry = (n, fut)
            self.waiting.append(entry)
            try:
                await asyncio.wait_for(asyncio.shield(fut), self.wait_s)
            except (TimeoutError, asyncio.CancelledError) as exc:
                if fut.done():  # admitted just as the wait ended: give the pairs back
                    self.active -= n
                    self._wake()
                else:
                    self.waiting.remove(entry)
                    fut.cancel()
                if isinstance(exc, asyncio.CancelledError):
                    raise
                raise self._busy(f"waited {self.wait_s:g} s for a turn") from None
        try:
            yield
        finally:
            self.active -= n
            self._wake()


__all__ = [
    "Admission",
    "RequestError",
    "content_type",
    "encode_json",
    "parse",
    "read_body",
    "validation_errors",
]
