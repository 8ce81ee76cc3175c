"""The one place where errors become HTTP responses.

Every error body is ``{"detail": "<one line saying what was wrong>", "error": "<kind>", ...}``,
with extra fields where they help (a dataset error's file, line and field; a request
validation error's field locations; a stored-but-untrusted calibration's id).

    ApiError subclasses           their status (401, 403, 404, 409, 422; an untrusted result 422)
    store.NotFoundError           404
    store.ConflictError           409
    runner.RunnerBusy             409
    drivers MotionRefused         409 (nothing moved; the message names the broken limit)
    drivers DeviceStateError      409 (the device is in the wrong state for the request)
    other drivers DriverError     503 (a device cannot be reached or reports a fault)
    cellcal DatasetError          422, with file, line, field
    other cellcal CalibrationError 422
    request validation (pydantic) 422, with the fields and why
    unknown path / method         404 / 405
    anything else                 500 with an error id, logged with its traceback
"""

from __future__ import annotations

import logging
import uuid

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from cellcal.errors import CalibrationError, DatasetError

from .store import ConflictError, NotFoundError

__all__ = [
    "ApiError",
    "BadRequest",
    "Unauthorized",
    "Forbidden",
    "NotFound",
    "Conflict",
    "UntrustedResult",
    "install_error_handlers",
]

log = logging.getLogger("cellcal.api")


class ApiError(Exception):
    """An error the API reports as it is: status, kind, message and optional extra fields."""

    status_code = 400
    kind = "bad_request"

    def __init__(self, detail: str, **extra):
        self.detail = detail
        self.extra = extra
        super().__init__(detail)


class BadRequest(ApiError):
    status_code = 422
    kind = "invalid_request"


class Unauthorized(ApiError):
    status_code = 401
    kind = "unauthorized"


class Forbidden(ApiError):
    status_code = 403
    kind = "forbidden"


class NotFound(ApiError):
    status_code = 404
    kind = "not_found"


class Conflict(ApiError):
    status_code = 409
    kind = "conflict"


class UntrustedResult(ApiError):
    """A calibration was computed and stored but failed the trust check."""

    status_code = 422
    kind = "untrusted_result"


def _body(status: int, kind: str, detail: str, headers: dict | None = None, **extra) -> JSONResponse:
    return JSONResponse({"detail": detail, "error": kind, **extra}, status_code=status, headers=headers)


def _loc(loc) -> str:
    return ".".join(str(p) for p in loc)


async def _api_error(request: Request, exc: ApiError) -> JSONResponse:
    headers = {"WWW-Authenticate": "ApiKey"} if exc.status_code == 401 else None
    return _body(exc.status_code, exc.kind, exc.detail, headers, **exc.extra)


def _plain(status: int, kind: str):
    """A handler answering ``status`` with ``kind`` and the exception's own message."""

    async def handler(request: Request, exc: Exception) -> JSONResponse:
        return _body(status, kind, str(exc))

    return handler


async def _dataset_error(request: Request, exc: DatasetError) -> JSONResponse:
    return _body(422, "dataset_error", str(exc), file=exc.file, line=exc.line, field=exc.field, reason=exc.reason)


async def _driver_error(request: Request, exc: Exception) -> JSONResponse:
    return _body(503, "device_error", f"{type(exc).__name__}: {exc}", headers={"Retry-After": "5"})


def _field(e: dict) -> str:
    loc = e.get("loc", ())
    return _loc(loc[:1] if e.get("type") == "json_invalid" else loc)


def _message(e: dict) -> str:
    if e.get("type") == "json_invalid":
        # loc is ("body", character offset); the decoder's own words say what it expected.
        loc = e.get("loc", ())
        at = f" at character {loc[1]}" if len(loc) > 1 else ""
        return f"request body is not valid JSON{at}: {(e.get('ctx') or {}).get('error', 'decode error')}"
    return str(e.get("msg", ""))


async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    errors = [{"field": _field(e), "message": _message(e), "type": str(e.get("type", ""))} for e in exc.errors()]
    first = errors[0] if errors else {"field": "", "message": "invalid request"}
    more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
    return _body(422, "validation_error", f"{first['field']}: {first['message']}{more}", errors=errors)


async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
    detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
    if exc.status_code == 404 and detail == "Not Found":
        detail = f"no such path {request.url.path}"
    elif exc.status_code == 405:
        detail = f"method {request.method} not allowed on {request.url.path}"
    return _body(exc.status_code, "http_error", detail, getattr(exc, "headers", None))


async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
    error_id = uuid.uuid4().hex[:12]
    log.error("error %s on %s %s", error_id, request.method, request.url.path, exc_info=exc)
    return _body(500, "internal_error", f"internal error {error_id}; the service log has the details", error_id=error_id)


def install_error_handlers(app: FastAPI) -> None:
    """Register every mapping above on ``app``."""
    from drivers.errors import DeviceStateError, DriverError, MotionRefused

    from .runner import RunnerBusy

    app.add_exception_handler(ApiError, _api_error)
    for exc_type, status, kind in ((NotFoundError, 404, "not_found"), (ConflictError, 409, "conflict"),
                                   (RunnerBusy, 409, "conflict"), (MotionRefused, 409, "motion_refused"),
                                   (DeviceStateError, 409, "device_state"), (CalibrationError, 422, "calibration_error")):
        app.add_exception_handler(exc_type, _plain(status, kind))
    app.add_exception_handler(DriverError, _driver_error)
    app.add_exception_handler(DatasetError, _dataset_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(Exception, _unexpected)
