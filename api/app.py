"""The calibration service's FastAPI application: create_app(settings).

    from api.app import create_app
    from api.settings import load_settings
    app = create_app(load_settings("cell.toml"))      # then: uvicorn.run(app, ...)

OpenAPI docs at /docs (schema at /openapi.json); every route under /v1.
"""

from __future__ import annotations

import gc
import sys
import threading
from collections.abc import Callable
from contextlib import asynccontextmanager

from fastapi import FastAPI

from cellcal import __version__

from .blas import limit_blas_threads
from .devices import Devices
from .errors import install_error_handlers
from .events import EventLog
from .routes import include_routes
from .runner import CampaignRunner
from .security import API_KEY_HEADER, KeyRing, prepare_keys
from .settings import Settings
from .store import Store
from .sweeps import SweepRunner

__all__ = ["create_app", "announce_key", "start_modbus", "SWEEPS_DIR"]

#: Where the service writes its sweeps (api/sweeps.py), under [service].data_dir.
SWEEPS_DIR = "sweeps"


def announce_key(key: str, settings: Settings) -> None:
    """Print a newly generated admin key, once, to stderr (it is stored only as a hash)."""
    print(
        f"cellcal serve: generated an admin API key (shown once; its hash is in {settings.service.generated_key_path}):\n"
        f"    {API_KEY_HEADER}: {key}",
        file=sys.stderr, flush=True,
    )


def start_modbus(app: FastAPI):
    """The Modbus TCP server of [modbus] (api.modbus), started if enabled; None otherwise."""
    cfg = app.state.settings.modbus
    if not cfg.enabled:
        return None
    from .modbus import ModbusServer
    from .plc import ServiceControl

    server = ModbusServer(ServiceControl(app), host=cfg.host, port=cfg.port, unit_id=cfg.unit_id,
                          allow_activate=cfg.allow_activate, activate_key=cfg.activate_key)
    server.start()
    return server


def create_app(settings: Settings, *, keyring: KeyRing | None = None, store: Store | None = None,
               on_new_key: Callable[[str, Settings], None] = announce_key, devices=None) -> FastAPI:
    """The service for ``settings``.

    keyring: the API keys (default: from settings, see api.security.prepare_keys; a key
    generated there is passed to on_new_key). store: an open Store (default: opened at
    settings.service.database_path); the app closes a store it opened when it shuts down.
    """
    if keyring is None:
        keyring, new_key = prepare_keys(settings)
        if new_key is not None:
            on_new_key(new_key, settings)
    own_store = store is None
    if own_store:
        store = Store(settings.service.database_path)
    settings.service.campaigns_path.mkdir(parents=True, exist_ok=True)
    devices = Devices(settings) if devices is None else devices
    events = EventLog()
    runner = CampaignRunner(store, devices, events)
    runner.recover()
    sweeps = SweepRunner(store, devices, events, settings, settings.service.data_dir / SWEEPS_DIR, campaigns=runner)
    sweeps.recover()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        limit_blas_threads()
        modbus = start_modbus(app)
        if settings.service.resume_interrupted:
            # Connecting can take seconds: not in the way of the service answering.
            threading.Thread(target=runner.resume_interrupted, name="resume-interrupted", daemon=True).start()
        # Everything imported and built so far lives as long as the service: out of the
        # collector's sight, a full collection does not stall every request in flight.
        gc.freeze()
        yield
        if modbus is not None:
            modbus.stop()
        runner.shutdown()
        sweeps.shutdown()
        devices.close()
        if own_store:
            store.close()

    app = FastAPI(
        title="cellcal",
        version=__version__,
        summary="Hand-eye calibration of a 2D LiDAR on a robot flange, as a service for the cell",
        description="Campaigns, calibrations and the active calibration of one robot cell. "
        f"Send an API key in the `{API_KEY_HEADER}` header (roles: read < operate < admin); "
        "/v1/health and /v1/ready need none. Every error body is "
        '`{"detail": "what was wrong", "error": "kind", ...}`.',
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.store = store
    app.state.keyring = keyring
    app.state.devices = devices
    app.state.events = events
    app.state.runner = runner
    app.state.sweeps = sweeps
    install_error_handlers(app)
    include_routes(app)
    return app
