"""The campaign and sweep events on the wire: server-sent events (text/event-stream), both ends.

The service sends each published event (api.events.EventLog) as one SSE message
``id: <id>\\nevent: <type>\\ndata: <the event's JSON>\\n\\n``, after a ``retry: 2000`` frame and
with ``: keep-alive`` comments while nothing happens (:func:`event_response`). Clients read it
with httpx-sse: :func:`read_events` / :func:`aread_events` yield the events' dicts (the retry
frame and the comments are no events).
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator, Callable, Iterator

import httpx
from httpx_sse import EventSource
from starlette.requests import Request
from starlette.responses import StreamingResponse

__all__ = ["RETRY", "KEEP_ALIVE", "frame", "event_response", "read_events", "aread_events"]

#: The reconnect delay a client is told (ms), first thing on every stream.
RETRY = "retry: 2000\n\n"
#: A comment line sent while no event comes, so proxies and clients see the stream alive.
KEEP_ALIVE = ": keep-alive\n\n"


def frame(ev: dict) -> str:
    """One published event (api.events.EventLog dict) as an SSE message."""
    return f"id: {ev['id']}\nevent: {ev['type']}\ndata: {json.dumps(ev)}\n\n"


def event_response(request: Request, log, owner_id: str, after: int, *, follow: bool,
                   is_last: Callable[[dict], bool], has_ended: Callable[[], bool]) -> StreamingResponse:
    """The events of campaign or sweep ``owner_id`` in ``log`` (api.events.EventLog) after id
    ``after``, as a text/event-stream response. With ``follow`` it stays open, a keep-alive a
    second while nothing comes, until an event for which ``is_last(event)`` holds is sent, or
    ``has_ended()`` with nothing more to send, or the client goes away."""

    async def stream():
        last = after
        yield RETRY
        while True:
            for ev in log.since(last, owner_id):
                last = ev["id"]
                yield frame(ev)
                if is_last(ev):
                    return
            if not follow or await request.is_disconnected():
                return
            if has_ended() and not log.since(last, owner_id):
                return
            if not await asyncio.to_thread(log.wait, log.last_id, 1.0):
                yield KEEP_ALIVE

    return StreamingResponse(stream(), media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})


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
