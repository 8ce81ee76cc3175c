"""The campaign events on the wire: server-sent events (text/event-stream), both ends.

The service sends each published event (api.events.EventLog) as one SSE message
``id: <id>\\nevent: <type>\\ndata: <the event's JSON>\\n\\n``, after a ``retry: 2000`` frame and
with ``: keep-alive`` comments while nothing happens. Clients read it with httpx-sse:
:func:`read_events` / :func:`aread_events` yield the events' dicts (the retry frame and the
comments are no events).
"""

from __future__ import annotations

import json
from collections.abc import AsyncIterator, Iterator

import httpx
from httpx_sse import EventSource

__all__ = ["RETRY", "KEEP_ALIVE", "frame", "read_events", "aread_events"]

#: The reconnect delay a client is told (ms), first thing on every stream.
RETRY = "retry: 2000\n\n"
#: A comment line sent while no event comes, so proxies and clients see the stream alive.
KEEP_ALIVE = ": keep-alive\n\n"


def frame(ev: dict) -> str:
    """One published event (api.events.EventLog dict) as an SSE message."""
    return f"id: {ev['id']}\nevent: {ev['type']}\ndata: {json.dumps(ev)}\n\n"


def read_events(response: httpx.Response) -> Iterator[dict]:
    """The events of an SSE response of ``GET /v1/campaigns/{id}/events``, in order, as the
    published dicts (api.events.event_from_dict types one). httpx_sse.SSEError if the response
    is not text/event-stream (an error body: check the status first)."""
    for sse in EventSource(response).iter_sse():
        if sse.data:
            yield sse.json()


async def aread_events(response: httpx.Response) -> AsyncIterator[dict]:
    """:func:`read_events` for an httpx.AsyncClient's streamed response."""
    async for sse in EventSource(response).aiter_sse():
        if sse.data:
            yield sse.json()
