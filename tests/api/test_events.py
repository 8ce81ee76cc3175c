"""The campaign events (api.events) and their SSE wire (api.sse): the published JSON of every
kind, field for field and in order, the SSE message bytes, a client's reading of a stream with
the retry frame and keep-alive comments, the typed round trip, and the README's table."""

from __future__ import annotations

import json
from pathlib import Path

import httpx
import pytest

from api import sse
from api.events import (
    ENVELOPE,
    EVENT_TYPES,
    SWEEP_EVENT_TYPES,
    CampaignInterrupted,
    Event,
    EventLog,
    LinkLost,
    LinkRestored,
    MovedWhileScanning,
    Moving,
    ResumeSkipped,
    RunStarted,
    SampleStored,
    StateChanged,
    TargetRejected,
    event_from_dict,
    markdown_table,
)

ROOT = Path(__file__).resolve().parents[2]

# One event of every kind and the JSON fields the runner published for it (after the envelope),
# in order: what the SSE clients and the README rely on.
EXAMPLES = [
    (CampaignInterrupted(samples=4), {"samples": 4}),
    (ResumeSkipped(reason="the robot is not armed"), {"reason": "the robot is not armed"}),
    (RunStarted(targets=12, already=5, samples=4), {"targets": 12, "already": 5, "samples": 4}),
    (StateChanged(state="paused", samples=3, target=4), {"state": "paused", "samples": 3, "target": 4}),
    (StateChanged(state="failed", samples=3, error="target 4: DriverTimeout: x", target=4),
     {"state": "failed", "samples": 3, "error": "target 4: DriverTimeout: x", "target": 4}),
    (StateChanged(state="done", samples=12), {"state": "done", "samples": 12}),
    (Moving(target=2, of=12), {"target": 2, "of": 12}),
    (MovedWhileScanning(target=2, moved_mm=0.12, moved_deg=0.001, attempt=0),
     {"target": 2, "moved_mm": 0.12, "moved_deg": 0.001, "attempt": 0}),
    (SampleStored(target=2, of=12, samples=3, progress=25.0), {"target": 2, "of": 12, "samples": 3, "progress": 25.0}),
    (TargetRejected(target=3, of=12, reason="no corner"), {"target": 3, "of": 12, "reason": "no corner"}),
    (LinkLost(target=3, device="scanner", error="ScannerLinkLost: x"),
     {"target": 3, "device": "scanner", "error": "ScannerLinkLost: x"}),
    (LinkRestored(target=3, device="robot", outage_s=0.812), {"target": 3, "device": "robot", "outage_s": 0.812}),
]


def test_every_kind_publishes_the_envelope_then_its_fields_in_order():
    log = EventLog()
    for n, (event, fields) in enumerate(EXAMPLES, start=1):
        ev = log.publish("cmp-1", event)
        assert list(ev) == [*ENVELOPE, *fields]  # key order too: the JSON text is unchanged
        assert ev["id"] == n and ev["campaign"] == "cmp-1" and ev["type"] == event.kind
        assert {k: ev[k] for k in fields} == fields
    assert {type(e).kind for e, _ in EXAMPLES} == set(EVENT_TYPES)  # every kind has an example
    assert [e["id"] for e in log.since(10)] == [11, 12] and log.last_id == len(EXAMPLES)


def test_event_kinds_are_the_wire_names():
    assert list(EVENT_TYPES) == ["interrupted", "resume_skipped", "started", "state", "moving",
                                 "moved_while_scanning", "sample", "rejected", "link_lost", "link_restored"]


def test_a_kind_is_defined_once_and_never_clashes_with_the_envelope():
    with pytest.raises(TypeError, match="taken"):
        type("Again", (Event,), {"kind": "sample", "__annotations__": {}})
    with pytest.raises(TypeError, match="envelope"):
        type("Clash", (Event,), {"kind": "clash", "__annotations__": {"time_s": "float"}})
    assert "clash" not in EVENT_TYPES


def test_the_sse_message_is_id_event_and_the_json_data():
    ev = EventLog().publish("cmp-1", SampleStored(target=0, of=2, samples=1, progress=50.0))
    assert sse.frame(ev) == f"id: 1\nevent: sample\ndata: {json.dumps(ev)}\n\n"


def _stream(text: str) -> httpx.Response:
    return httpx.Response(200, headers={"content-type": "text/event-stream"}, content=text.encode())


def test_a_client_reads_the_events_and_skips_the_retry_frame_and_keep_alives():
    log = EventLog()
    published = [log.publish("cmp-1", e) for e, _ in EXAMPLES]
    text = sse.RETRY + "".join(sse.frame(ev) + (sse.KEEP_ALIVE if k % 3 == 0 else "") for k, ev in enumerate(published))
    got = list(sse.read_events(_stream(text)))
    assert got == json.loads(json.dumps(published))
    assert [event_from_dict(d) for d in got] == [e for e, _ in EXAMPLES]  # typed round trip


def test_a_client_refuses_what_is_not_an_event_stream():
    r = httpx.Response(404, headers={"content-type": "application/json"}, content=b'{"detail": "no campaign"}')
    with pytest.raises(httpx.HTTPError, match="text/event-stream"):
        list(sse.read_events(r))


@pytest.mark.parametrize("d, message", [
    ({"id": 7, "type": "teleported", "target": 1}, "event 7: unknown type 'teleported'"),
    ({"id": 8, "type": "moving", "target": 1, "of": 2, "speed": 3}, r"event 8 \(moving\): unknown fields \['speed'\]"),
    ({"id": 9, "type": "moving", "target": 1}, r"event 9 \(moving\): .*'of'"),
])
def test_an_event_that_does_not_fit_its_kind_is_named(d, message):
    with pytest.raises(ValueError, match=message):
        event_from_dict(d)


def test_the_readme_lists_the_event_kinds_from_the_code():
    table = markdown_table()
    assert all(f"| `{kind}` |" in table for kind in EVENT_TYPES)
    assert table in (ROOT / "README.md").read_text(), "README.md: paste api.events.markdown_table()"


def test_the_readme_lists_the_sweep_event_kinds_from_the_code():
    table = markdown_table(SWEEP_EVENT_TYPES)
    assert all(f"| `{kind}` |" in table for kind in SWEEP_EVENT_TYPES) and "sweep id" in table
    assert table in (ROOT / "README.md").read_text(), "README.md: paste api.events.markdown_table(SWEEP_EVENT_TYPES)"
