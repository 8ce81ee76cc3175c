"""The REST routes, all under /v1: health and readiness, campaigns, calibrations."""

from __future__ import annotations

from fastapi import FastAPI

from . import calibrations, campaigns, health

__all__ = ["include_routes", "API_PREFIX"]

API_PREFIX = "/v1"


def include_routes(app: FastAPI) -> None:
    for module in (health, campaigns, calibrations):
        app.include_router(module.router, prefix=API_PREFIX)
