"""What routes get from the application: its settings and store (set up by api.app.create_app).

Async on purpose: FastAPI runs a plain ``def`` dependency in its threadpool, a hop that cost more
than these lookups themselves under many concurrent clients."""

from __future__ import annotations

from fastapi import Request

from ..settings import Settings
from ..store import Store


async def get_store(request: Request) -> Store:
    return request.app.state.store


async def get_settings(request: Request) -> Settings:
    return request.app.state.settings
