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
are streamed too.  It is read by one :class:`EventFeed` per event loop (the
:class:`StreamHub`'s), not by every stream: a task that reads the new rows
every :data:`POLL_S` seconds, or at once when the engine's listener wakes it
on a state change, encodes each event once, keeps the newest
:data:`WINDOW` of them in memory and wakes the streams; it also reads the
engine's live counters once per :data:`PROGRESS_S` for every stream.  A
stream sends from that window, and reads the table itself only while it
catches up with history older than the window.  So fifty open streams cost
what one does, and none of them waits for a worker thread or SQLite while
the run measures.  The feed runs while a stream is open; streams end when
the service begins to shut down, so the server never waits on an open
stream.

The stream is a plain :class:`starlette.responses.StreamingResponse` of
bytes built with FastAPI's ``format_sse_event``: FastAPI's own
``EventSourceResponse`` logs an exception group whenever a client goes away
while an event is pending (FastAPI 0.167), which a dashboard closing a tab
does all the time.
"""

from __future__ import annotations

import asyncio
import bisect
import json
import time

import anyio
from fastapi.sse import format_sse_event

from ..jsonable import jsonable

#: Seconds between two looks at the events table when nothing woke the feed.
POLL_S = 0.1
#: Seconds between two progress events of a run.
PROGRESS_S = 1.0
#: Events read at once.
PAGE = 500
#: Events the feed keeps in memory (a stream further behind reads the table until it catches up).
WINDOW = 2000
#: Reconnection delay suggested to clients (ms).
RETRY_MS = 2000


def _encode(event):
    return format_sse_event(id=str(event["id"]), event=event["kind"], data_str=_json(jsonable(event)))


class EventFeed:
    """The one reader of the events table for every stream of an event loop (module docstring).

    ``floor``: every event with a larger id (up to ``cursor``, the newest
    read) is in the window; ``progress``: the engine's live counters of
    every run it holds, refreshed each :data:`PROGRESS_S` (``progress_version``
    counts the refreshes); ``changed``: an :class:`asyncio.Event` set (and
    replaced) whenever any of them moved.
    """

    def __init__(self, service):
        self.service = service
        self.floor = self.cursor = 0
        self.ids, self.items = [], []  # ascending ids; (run_id, encoded bytes)
        self.progress, self.progress_version = [], 0
        self.changed = asyncio.Event()
        self.subscribers = 0
        self.failure = None
        self._poke = asyncio.Event()
        self._task = None
        self._started = None

    async def subscribe(self):
        """Count a stream in (starting the feed if it is not running), once the feed knows where the table is."""
        self.subscribers += 1
        if self._task is None or self._task.done():
            self._started = asyncio.Event()
            self._task = asyncio.get_running_loop().create_task(self._run())
        await self._started.wait()

    def unsubscribe(self):
        self.subscribers -= 1

    def poke(self):
        """Read the table now (in the loop's thread)."""
        self._poke.set()

    def since(self, cursor):
        """``(id, run_id, bytes)`` of the window's events with id > ``cursor`` (>= ``floor``)."""
        start = bisect.bisect_right(self.ids, cursor)
        return [(self.ids[i], *self.items[i]) for i in range(start, len(self.ids))]

    def _publish(self):
        changed, self.changed = self.changed, asyncio.Event()
        changed.set()

    async def _run(self):
        service = self.service
        try:
            self.floor = self.cursor = await anyio.to_thread.run_sync(service.store.last_event_id)
            self.ids, self.items = [], []
            self.failure = None
            self._started.set()
            last_progress = 0.0
            while self.subscribers > 0 and not service.closing.is_set():
                self._poke.clear()
                events = await anyio.to_thread.run_sync(service.store.events, None, self.cursor, PAGE)
                for event in events:
                    self.ids.append(event["id"])
                    self.items.append((event["run_id"], _encode(event)))
                if events:
                    self.cursor = events[-1]["id"]
                if len(self.ids) > 2 * WINDOW:
                    self.floor = self.ids[-WINDOW - 1]
                    del self.ids[:-WINDOW], self.items[:-WINDOW]
                now = time.monotonic()
                progress = now - last_progress >= PROGRESS_S
                if progress:
                    last_progress = now
                    self.progress, self.progress_version = service.live_progress(None), self.progress_version + 1
                if events or progress:
                    self._publish()
                if len(events) == PAGE:
                    continue
                with anyio.move_on_after(min(POLL_S, max(0.0, last_progress + PROGRESS_S - time.monotonic()))):
                    await self._poke.wait()
        except Exception as error:  # the streams re-raise it, unless the service is closing
            self.failure = error
        finally:
            self._started.set()
            self._publish()


class StreamHub:
    """The event streams of one event loop: their :class:`EventFeed`, woken by :meth:`wake_threadsafe` (any thread)."""

    def __init__(self, loop):
        self.loop = loop
        self._feed = None

    def feed(self, service):
        if self._feed is None:
            self._feed = EventFeed(service)
        return self._feed

    def wake_threadsafe(self):
        self.loop.call_soon_threadsafe(self._wake)

    def _wake(self):
        if self._feed is not None:
            self._feed.poke()
            self._feed._publish()  # a stream checks whether the service is closing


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
    feed = hub.feed(service)
    yield format_sse_event(comment=f"gonio events after id {after}", retry=RETRY_MS)
    await feed.subscribe()
    try:
        cursor = after
        last_beat = time.monotonic()
        sent_progress = {}
        progress_seen = None
        while not service.closing.is_set():
            if feed.failure is not None:
                raise feed.failure
            changed = feed.changed  # grabbed first: a change while we send still wakes the wait below
            if cursor < feed.floor:  # history older than the window: from the table
                known = feed.cursor
                events = await anyio.to_thread.run_sync(service.store.events, run_id, cursor, PAGE)
                for event in events:
                    cursor = event["id"]
                    yield _encode(event)
                if len(events) < PAGE:
                    cursor = max(cursor, known)  # every event up to the feed's newest was in that read
                continue
            for event_id, event_run, data in feed.since(cursor):
                cursor = event_id
                if run_id is None or event_run == run_id:
                    yield data
            if feed.progress_version != progress_seen:
                progress_seen = feed.progress_version
                for view in feed.progress:
                    key = view["run_id"]
                    if (run_id is None or key == run_id) and sent_progress.get(key) != (view["state"], view["done"]):
                        sent_progress[key] = (view["state"], view["done"])
                        yield format_sse_event(event="progress", data_str=_json(view))
            now = time.monotonic()
            if now - last_beat >= heartbeat_s:
                last_beat = now
                yield format_sse_event(comment="heartbeat")
            with anyio.move_on_after(max(0.0, last_beat + heartbeat_s - time.monotonic())):
                await changed.wait()
    except Exception:
        if not service.closing.is_set():
            raise
    finally:
        feed.unsubscribe()


__all__ = ["EventFeed", "StreamHub", "event_stream", "parse_cursor"]
