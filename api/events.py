"""The events of campaigns and sweeps: one typed class per kind, the log the service keeps of them.

An event is a frozen dataclass with a ``kind`` (its SSE ``event:`` name and the JSON ``type``)
and its fields. :class:`EventLog` publishes one as a dict, the event's fields after the envelope
``{"id", "campaign", "type", "time_s"}``; that dict is what ``GET /v1/campaigns/{id}/events``
sends (api.sse) and what :func:`event_from_dict` turns back into the typed event. Fields are
JSON values: ints, floats, strings; ``target`` is a 0-based index into the plan's targets.
A field whose default is None is left out of the dict while it is None.

:data:`EVENT_TYPES` lists every campaign kind; :func:`markdown_table` is the README's table of
them. A sweep (api/sweeps.py) publishes the kinds of :data:`SWEEP_EVENT_TYPES` (subclasses of
:class:`SweepEvent`, named ``sweep_...``) in the same log, its id in the envelope's ``campaign``
key, on ``GET /v1/sweeps/{id}/events``; ``markdown_table(SWEEP_EVENT_TYPES)`` is their table.
A kind is unique across both.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import ClassVar

__all__ = ["Event", "SweepEvent", "SweepStarted", "SweepPassStarted", "SweepPassDone", "SweepProgress",
           "SweepFinished", "SWEEP_EVENT_TYPES", "CampaignInterrupted", "ResumeSkipped", "RunStarted", "StateChanged", "Moving",
           "MovedWhileScanning", "SampleStored", "TargetRejected", "LinkLost", "LinkRestored",
           "EVENT_TYPES", "ENVELOPE", "EventLog", "event_from_dict", "markdown_table"]

#: The keys every published event has before its own fields: ``id`` (increasing across the
#: service's life, the SSE ``Last-Event-ID``), ``campaign`` (its id), ``type`` (the kind),
#: ``time_s`` (host wall clock when it was published, s).
ENVELOPE = ("id", "campaign", "type", "time_s")

#: kind -> event class, in the order a run meets them (filled by Event subclasses).
EVENT_TYPES: dict[str, type[Event]] = {}
#: kind -> event class of a sweep's events (filled by SweepEvent subclasses).
SWEEP_EVENT_TYPES: dict[str, type[Event]] = {}


@dataclass(frozen=True)
class Event:
    """One thing that happened to a campaign; subclasses set ``kind`` and their fields."""

    kind: ClassVar[str] = ""
    #: the registry a subclass's kind goes into
    registry: ClassVar[dict] = EVENT_TYPES

    def __init_subclass__(cls, **kw):
        super().__init_subclass__(**kw)
        if "kind" not in cls.__dict__ and "registry" in cls.__dict__:
            return  # a family's base class (SweepEvent), not a kind of its own
        if not cls.kind or cls.kind in EVENT_TYPES or cls.kind in SWEEP_EVENT_TYPES:
            raise TypeError(f"event class {cls.__name__}: kind {cls.kind!r} is empty or taken")
        if cls.kind in ENVELOPE or any(k in ENVELOPE for k in cls.__annotations__):
            raise TypeError(f"event class {cls.__name__}: a kind or field clashes with the envelope {ENVELOPE}")
        cls.registry[cls.kind] = cls

    def to_dict(self) -> dict:
        """The event's own fields, in declaration order (a None optional field left out)."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if v is None and f.default is None:
                continue
            out[f.name] = v
        return out


@dataclass(frozen=True)
class CampaignInterrupted(Event):
    """At service start: the campaign was left running or paused by a service that died; it is
    marked ``interrupted`` with its stored ``samples`` kept."""

    kind: ClassVar[str] = "interrupted"
    samples: int


@dataclass(frozen=True)
class ResumeSkipped(Event):
    """At service start (``resume_interrupted``): the interrupted campaign was not resumed, for
    ``reason`` (the robot not armed or unreachable, another campaign running...)."""

    kind: ClassVar[str] = "resume_skipped"
    reason: str


@dataclass(frozen=True)
class RunStarted(Event):
    """The run began: ``targets`` in the plan, ``already`` handled by an earlier run (stored or
    rejected; they are not taken again), ``samples`` stored so far."""

    kind: ClassVar[str] = "started"
    targets: int
    already: int
    samples: int


@dataclass(frozen=True)
class StateChanged(Event):
    """The campaign's status became ``state`` (api.runner.CampaignState: running, paused, done,
    failed, aborted, interrupted) with ``samples`` stored (``partial`` of them partial, left out
    while none); ``error`` says why it failed, ``target`` where it paused, resumed or stopped.
    The stream ends after done, failed or aborted."""

    kind: ClassVar[str] = "state"
    state: str
    samples: int
    error: str | None = None
    target: int | None = None
    partial: int | None = None


@dataclass(frozen=True)
class Moving(Event):
    """The robot was sent to target ``target`` of ``of``."""

    kind: ClassVar[str] = "moving"
    target: int
    of: int


@dataclass(frozen=True)
class MovedWhileScanning(Event):
    """The pose read after the scans of ``target`` differs from the settled one by ``moved_mm``
    / ``moved_deg`` (more than ``still_mm`` / ``still_deg``): scanned again; ``attempt`` 0-based."""

    kind: ClassVar[str] = "moved_while_scanning"
    target: int
    moved_mm: float
    moved_deg: float
    attempt: int


@dataclass(frozen=True)
class SampleStored(Event):
    """Target ``target`` of ``of`` gave a sample, stored (fsynced): ``samples`` in the campaign,
    ``progress`` how far through the plan, percent of ``of`` (target + 1; 0.1). A partial
    sample (no corner in its scan, but face points the solve uses: cellcal.partial) has
    ``reason``, why its corner was not found; ``partial`` counts the partial ones among
    ``samples`` (left out while there are none)."""

    kind: ClassVar[str] = "sample"
    target: int
    of: int
    samples: int
    progress: float
    partial: int | None = None
    reason: str | None = None


@dataclass(frozen=True)
class TargetRejected(Event):
    """Target ``target`` of ``of`` gave no sample, for ``reason`` (kept in rejected.jsonl): a
    refused move, a pose that kept moving, no corner and too few returns for a partial sample, a
    repeated view, an inconsistent pose."""

    kind: ClassVar[str] = "rejected"
    target: int
    of: int
    reason: str


@dataclass(frozen=True)
class LinkLost(Event):
    """At ``target``, the link to ``device`` (robot or scanner) was lost with ``error``;
    the runner connects again for up to ``reconnect_s``."""

    kind: ClassVar[str] = "link_lost"
    target: int
    device: str
    error: str


@dataclass(frozen=True)
class LinkRestored(Event):
    """After a ``link_lost`` at ``target``: robot and scanner answer again after ``outage_s``
    (s, 0.001); the target is taken again."""

    kind: ClassVar[str] = "link_restored"
    target: int
    device: str
    outage_s: float


@dataclass(frozen=True)
class SweepEvent(Event):
    """One thing that happened to a sweep (api/sweeps.py); pass numbers are 1-based."""

    registry: ClassVar[dict] = SWEEP_EVENT_TYPES


@dataclass(frozen=True)
class SweepStarted(SweepEvent):
    """The sweep is at its start pose and recording: ``passes`` straight moves at ``speed_mm_s``
    (mm/s) follow (a sweep: from the start pose to the end pose and back; a sweep campaign: its
    plan's segments)."""

    kind: ClassVar[str] = "sweep_started"
    passes: int
    speed_mm_s: float


@dataclass(frozen=True)
class SweepPassStarted(SweepEvent):
    """Pass ``number`` of ``of`` began: the robot moves to the ``toward`` pose ("to" or "from" in a
    sweep, "waypoint k" in a sweep campaign)."""

    kind: ClassVar[str] = "sweep_pass"
    number: int
    of: int
    toward: str


@dataclass(frozen=True)
class SweepPassDone(SweepEvent):
    """Pass ``number`` of ``of`` ended at its pose, with ``scans`` and ``poses`` recorded so far."""

    kind: ClassVar[str] = "sweep_pass_done"
    number: int
    of: int
    scans: int
    poses: int


@dataclass(frozen=True)
class SweepProgress(SweepEvent):
    """About once a second while recording: ``scans`` and ``poses`` written so far, and the
    scans dropped so far (``scans_dropped``, all reasons)."""

    kind: ClassVar[str] = "sweep_progress"
    scans: int
    poses: int
    scans_dropped: int


@dataclass(frozen=True)
class SweepFinished(SweepEvent):
    """The sweep ended in ``state`` (done or failed) with ``scans`` and ``poses`` kept in its
    directory; ``reason`` says why it failed. The stream ends after it."""

    kind: ClassVar[str] = "sweep_state"
    state: str
    scans: int
    poses: int
    reason: str | None = None


def event_from_dict(d: Mapping) -> Event:
    """The typed event of a published dict (as the SSE stream's ``data`` carries it); the
    envelope keys are not part of it. ValueError naming the kind or fields that do not fit."""
    kind = d.get("type")
    cls = EVENT_TYPES.get(kind) or SWEEP_EVENT_TYPES.get(kind)
    if cls is None:
        known = ", ".join([*EVENT_TYPES, *SWEEP_EVENT_TYPES])
        raise ValueError(f"event {d.get('id')}: unknown type {kind!r} (known: {known})")
    data = {k: v for k, v in d.items() if k not in ENVELOPE}
    names = {f.name for f in dataclasses.fields(cls)}
    extra = sorted(set(data) - names)
    if extra:
        raise ValueError(f"event {d.get('id')} ({kind}): unknown fields {extra}")
    try:
        return cls(**data)
    except TypeError as e:
        raise ValueError(f"event {d.get('id')} ({kind}): {e}") from None


class EventLog:
    """Events of every campaign, in order, each the dict of :data:`ENVELOPE` and the event's
    fields, ``id`` increasing across the service's life. Keeps the last ``capacity`` events;
    :meth:`since` returns those after an id, :meth:`wait` blocks for new ones."""

    def __init__(self, capacity: int = 10000):
        self._events: list[dict] = []
        self._next = 1
        self._cond = threading.Condition()
        self.capacity = capacity

    def publish(self, campaign_id: str, event: Event) -> dict:
        """Append ``event`` of campaign ``campaign_id``; returns its published dict."""
        with self._cond:
            ev = {"id": self._next, "campaign": campaign_id, "type": event.kind, "time_s": time.time(),
                  **event.to_dict()}
            self._next += 1
            self._events.append(ev)
            if len(self._events) > self.capacity:
                del self._events[: len(self._events) - self.capacity]
            self._cond.notify_all()
            return ev

    def since(self, last_id: int = 0, campaign_id: str | None = None) -> list[dict]:
        with self._cond:
            return [e for e in self._events if e["id"] > last_id and (campaign_id is None or e["campaign"] == campaign_id)]

    def wait(self, last_id: int, timeout_s: float) -> bool:
        """True once an event newer than last_id exists, False after timeout_s."""
        with self._cond:
            return self._cond.wait_for(lambda: self._next - 1 > last_id, timeout=timeout_s)

    @property
    def last_id(self) -> int:
        with self._cond:
            return self._next - 1


def _type_name(t) -> str:
    return {"int": "int", "float": "float", "str": "str", "str | None": "str, optional",
            "int | None": "int, optional"}.get(str(t), str(t))


def markdown_table(types: Mapping[str, type[Event]] = EVENT_TYPES) -> str:
    """The README's table of the event kinds of ``types`` (the campaigns' by default, or
    SWEEP_EVENT_TYPES): kind, fields (with types), when it is sent."""
    whose = "sweep" if types is SWEEP_EVENT_TYPES else "campaign"
    rows = ["| event | fields | sent when |", "| --- | --- | --- |",
            "| (every event) | " + ", ".join(f"`{k}`" for k in ENVELOPE)
            + f" | the envelope: id (the SSE `Last-Event-ID`), {whose} id, kind, host time published (s) |"]
    for kind, cls in types.items():
        fields = ", ".join(f"`{f.name}` ({_type_name(f.type)})" for f in dataclasses.fields(cls))
        when = " ".join(cls.__doc__.split()).replace("``", "`")
        rows.append(f"| `{kind}` | {fields} | {when} |")
    return "\n".join(rows) + "\n"
