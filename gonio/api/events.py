"""Server-sent events: the store's events table as a live ``text/event-stream``.

Each stored event (a run's state changes, calibrations, faults, online
estimates, the final reconstruction) goes out once, in id order, as::

    id: 42
    event: state
    data: {"id": 42, "run_id": 3, "time": ..., "kind": "state", "data": {"state": "running", ...}}

so a client that reconnects with ``Last-Event-ID: 42`` (browsers do it by
themselves) gets exactly what it missed.  ``?after=ID`` starts after an id,
``?after=latest`` at the newest one (a page that reads the present over
REST needs no history, which grows with the store).  Between them, ``progress`` events
(no ``id``: they are not stored, and a reconnect need not replay them) carry
the live counters of the runs the stream follows, at most once a second and
only when they changed, and a comment line ``: heartbeat`` every
``heartbeat_s`` seconds keeps proxies from closing an idle stream.

The table is the single source, so events written by other threads or
processes (the online reconstruction, ``gonio acquire`` on the same store)
are streamed too.  A stream reads it from a worker thread and then sleeps on
a :class:`StreamHub` that the engine's listener wakes on every state change,
with a short timeout for everything else; it ends when the service begins
to shut down, so the server never waits on an open stream.

The stream is a plain :class:`starlette.responses.StreamingResponse` of
bytes built with FastAPI's ``format_sse_event``: FastAPI's own
``EventSourceResponse`` logs an exception group whenever a client goes away
while an event is pending (FastAPI 0.167), which a dashboard closing a tab
does all the time.
"""

from __future__ import annotations

import asyncio
import json
import time

import anyio
from fastapi.sse import format_sse_event

from ..jsonable import jsonable

#: Seconds between two looks at the events table when nothing woke the stream.
POLL_S = 0.5
#: Seconds between two progress events of a run.
PROGRESS_S = 1.0
#: Events read at once.
PAGE = 500
#: Reconnection delay suggested to clients (ms).
RETRY_MS = 2000


class StreamHub:
    """Wakes every stream of one event loop; :meth:`wake_threadsafe` may be called from any thread."""

    def __init__(self, loop):
        self.loop = loop
        self._event = asyncio.Event()

    def wake_threadsafe(self):
        self.loop.call_soon_threadsafe(self._wake)

    def _wake(self):
        event, self._event = self._event, asyncio.Event()
        event.set()

    async def wait(self, timeout):
        """Until the next wake-up, at most ``timeout`` seconds."""
        event = self._event
        with anyio.move_on_after(timeout):
            await event.wait()


def _json(value):
    return json.dumps(value, allow_nan=False, separators=(",", ":"))


def _event_id(text):
    try:
        value = int(text.strip())
    except ValueError:
        return -1
    return value


def parse_cursor(after, last_event_id, latest):
    """The id to stream after; ValueError names a bad ``after`` or header.

    ``?after=ID`` wins over ``Last-Event-ID``.  ``?after=latest`` streams
    only what happens from now on (``latest()``: the newest stored id), so
    a page that read the current state over REST is not sent the whole
    history; but a browser reconnecting it sends ``Last-Event-ID``, and
    that wins then, so nothing in between is lost.  Neither: from the start.
    """
    header = None if last_event_id is None or not last_event_id.strip() else last_event_id
    if header is not None and _event_id(header) < 0:
        raise ValueError(f"Last-Event-ID {last_event_id!r} is not an event id (an integer >= 0)")
    if after is None:
        return 0 if header is None else _event_id(header)
    if after.strip() == "latest":
        return latest() if header is None else _event_id(header)
    value = _event_id(after)
    if value < 0:
        raise ValueError(f"after {after!r} is not an event id (an integer >= 0) or 'latest'")
    return value


async def event_stream(service, hub, run_id=None, after=0, heartbeat_s=15.0):
    """The bytes of the stream: the events of run ``run_id`` (every run when None) with id > ``after``, then live.

    Live: the events stored from then on, progress events and heartbeats (module docstring).
    """

    cursor = after
    yield format_sse_event(comment=f"gonio events after id {after}", retry=RETRY_MS)
    last_beat = time.monotonic()
    sent_progress = {}
    last_progress = 0.0
    while not service.closing.is_set():
        try:
            events = await anyio.to_thread.run_sync(service.store.events, run_id, cursor, PAGE)
        except Exception:
            if service.closing.is_set():
                break
            raise
        for event in events:
            cursor = event["id"]
            yield format_sse_event(id=str(event["id"]), event=event["kind"], data_str=_json(jsonable(event)))
        if len(events) == PAGE:
            continue
        now = time.monotonic()
        if now - last_progress >= PROGRESS_S:
            last_progress = now
            for view in service.live_progress(run_id):
                key = view["run_id"]
                if sent_progress.get(key) != (view["state"], view["done"]):
                    sent_progress[key] = (view["state"], view["done"])
                    yield format_sse_event(event="progress", data_str=_json(view))
        if now - last_beat >= heartbeat_s:
            last_beat = now
            yield format_sse_event(comment="heartbeat")
        await hub.wait(min(POLL_S, heartbeat_s))


__all__ = ["StreamHub", "event_stream", "parse_cursor"]
