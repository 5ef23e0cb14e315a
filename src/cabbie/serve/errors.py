"""The one error shape of every cabbie app (the grid's, ``--live``'s and the roads'), for every
status: ``{"message": "<field>: <what is wrong>", "code": "<machine-readable>", "detail":
[...]}`` (``CODES``), each ``detail`` entry naming its ``field``.
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException

from cabbie.errors import CabbieError, shorten
from cabbie.serve.limits import RequestError, validation_errors
from cabbie.serve.service import FieldError


def field_name(loc: tuple[Any, ...] | list[Any]) -> str:
    """Return a validation error's place as a field path: ``("body", "pairs", 3, "origin",
    "lon")`` -> ``pairs[3].origin.lon`` (``body`` alone for the whole body)."""
    parts = list(loc)
    if len(parts) > 1 and parts[0] in ("body", "query", "path"):
        parts = parts[1:]
    out = ""
    for p in parts:
        p = p if isinstance(p, int) else shorten(str(p))  # an unknown key may be any size
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out or "body"


def invalid_answer(exc: RequestValidationError) -> JSONResponse:
    """Return the 4xx of a request that failed validation, its fields named."""
    errors = exc.errors()
    malformed = any(e.get("type") == "json_invalid" for e in errors)
    lines = []
    for e in errors[:5]:
        where = field_name(e.get("loc", ()))
        if e.get("type") == "json_invalid":
            why = (e.get("ctx") or {}).get("error", "invalid JSON")
            lines.append(f"body: malformed JSON ({shorten(str(why))})")
        else:
            lines.append(f"{where}: {shorten(str(e.get('msg', 'invalid')), 200)}")
    detail = [
        {
            "loc": [p if isinstance(p, int) else shorten(str(p)) for p in e.get("loc", ())],
            "msg": shorten(str(e.get("msg", "")), 200),
            "type": e.get("type"),
            "field": field_name(e.get("loc", ())),
        }
        for e in errors[:20]
    ]
    return JSONResponse(
        {
            "message": "; ".join(lines),
            "code": "malformed_json" if malformed else "invalid_field",
            "detail": jsonable_encoder(detail),
        },
        status_code=400 if malformed else 422,
    )


#: The machine-readable ``code`` of every error answer, by status (one error shape for all).
CODES = {
    400: "bad_body",
    401: "unauthorized",
    404: "not_found",
    405: "method_not_allowed",
    408: "body_timeout",
    413: "too_large",
    415: "unsupported_media_type",
    422: "invalid_field",
    503: "busy",
}


def error(status: int, message: str, detail: list[Any], headers: Any = None) -> JSONResponse:
    """Return the one error shape: ``{"message", "code", "detail"}``."""
    body = {"message": message, "code": CODES.get(status, "error"), "detail": detail}
    return JSONResponse(body, status_code=status, headers=headers)


def add_error_handlers(app: FastAPI) -> None:
    """Answer every error of ``app`` in the one shape: validation (400 malformed, 422), the
    request limits' refusals, a field the run cannot answer, any other CabbieError (422), and
    Starlette's own (404 no such endpoint, 405 with Allow)."""

    @app.exception_handler(RequestValidationError)
    async def invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        return invalid_answer(exc)

    @app.exception_handler(ValidationError)
    async def invalid_body(request: Request, exc: ValidationError) -> JSONResponse:
        return invalid_answer(RequestValidationError(validation_errors(exc)))

    @app.exception_handler(RequestError)
    async def refused(request: Request, exc: RequestError) -> JSONResponse:
        detail = [{"field": "body", "msg": str(exc)}]
        return error(exc.status, str(exc), detail, exc.headers)

    @app.exception_handler(FieldError)
    async def field_error(request: Request, exc: FieldError) -> JSONResponse:
        return error(exc.status, str(exc), [{"field": exc.field, "msg": exc.reason}])

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        where = f"{request.method} {shorten(request.url.path)}"
        if exc.status_code == 404:
            message = f"{where}: no such endpoint (see /docs)"
        elif exc.status_code == 405:
            headers = {k.lower(): v for k, v in (exc.headers or {}).items()}
            allow = headers.get("allow", "?")
            message = f"{where}: method not allowed (allowed: {allow})"
        else:
            message = f"{where}: {shorten(str(exc.detail))}"
        return error(exc.status_code, message, [], exc.headers)

    @app.exception_handler(CabbieError)
    async def cabbie_error(request: Request, exc: CabbieError) -> JSONResponse:
        status = int(getattr(exc, "status", 422))
        field = str(getattr(exc, "field", "body"))
        return error(status, str(exc), [{"field": field, "msg": str(exc)}])


__all__ = ["CODES", "add_error_handlers", "error", "field_name", "invalid_answer"]
