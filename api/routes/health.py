"""Liveness and readiness (no key needed: load balancers and PLC watchdogs poll them)."""

from __future__ import annotations

import sqlite3

from fastapi import APIRouter, Depends
from fastapi.responses import JSONResponse
from pydantic import BaseModel

from ..settings import Settings
from ..store import Store, StoreError
from .deps import get_settings, get_store

router = APIRouter(tags=["health"])

# Device drivers are not wired into the service yet (issues 4, 5): readiness says so rather
# than report a device state nobody measured.
DEVICE_NOT_CONFIGURED = "not configured"
DEVICE_NOT_CONNECTED = "configured, not connected: the service does not drive devices yet"


class Health(BaseModel):
    status: str


class DeviceStatus(BaseModel):
    status: str
    address: str | None = None


class Ready(BaseModel):
    ready: bool
    cell: str
    store: str
    schema_version: int | None
    devices: dict[str, DeviceStatus]


@router.get("/health", response_model=Health, summary="liveness: the process answers")
async def health() -> Health:
    return Health(status="ok")


def _device(cfg, address: str | None) -> DeviceStatus:
    if cfg is None:
        return DeviceStatus(status=DEVICE_NOT_CONFIGURED)
    return DeviceStatus(status=DEVICE_NOT_CONNECTED, address=address)


@router.get("/ready", response_model=Ready, summary="readiness: the store is reachable; device status",
            responses={503: {"model": Ready}})
def ready(store: Store = Depends(get_store), settings: Settings = Depends(get_settings)):
    try:
        store.ping()
        version, store_state, ok = store.schema_version(), "ok", True
    except (sqlite3.Error, StoreError) as e:
        version, store_state, ok = None, f"unreachable: {e}", False
    body = Ready(
        ready=ok, cell=settings.service.cell, store=store_state, schema_version=version,
        devices={
            "robot": _device(settings.robot, settings.robot and settings.robot.address),
            "scanner": _device(settings.scanner, settings.scanner and settings.scanner.address),
        },
    )
    return body if ok else JSONResponse(body.model_dump(), status_code=503)
