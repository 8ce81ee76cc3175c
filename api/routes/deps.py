"""What routes get from the application: its settings and store (set up by api.app.create_app)."""

from __future__ import annotations

from fastapi import Request

from ..settings import Settings
from ..store import Store


def get_store(request: Request) -> Store:
    return request.app.state.store


def get_settings(request: Request) -> Settings:
    return request.app.state.settings
