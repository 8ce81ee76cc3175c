"""The REST routes, all under /v1: health and readiness, devices, plans, campaigns (and their
automated runs), sweeps, calibrations."""

from __future__ import annotations

from fastapi import FastAPI

from . import acquisition, calibrations, campaigns, health, sweeps

__all__ = ["include_routes", "API_PREFIX"]

API_PREFIX = "/v1"


def include_routes(app: FastAPI) -> None:
    for module in (health, acquisition, campaigns, sweeps, calibrations):
        app.include_router(module.router, prefix=API_PREFIX)
