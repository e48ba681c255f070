"""``gonio bench service``: readings per second end to end through the REST API, unloaded and under load.

A real ``gonio serve`` process (uvicorn on a free loopback port, a fresh
store in a temporary folder) is started.  Through the HTTP API the bench
registers a simulator device (the service launches ``gonio sim --speed 0``
on a socket, so the rig takes no simulated time and what is timed is the
serial link, the engine, the store and the service), plans a run at
``rate`` (5 %: about 44,000 readings), creates it with the material as its
reference and starts it; the service reconstructs online (every fifth of
the plan) while it measures.

It does that in pairs, one after the other, each with a fresh service and
simulator: **unloaded** (one poller) and **loaded** (``pollers`` pollers
polling ``GET /runs/{id}`` every ``interval`` seconds each, and ``streams``
server-sent-event streams, half following ``/runs/{id}/events/stream`` and
half ``/events``).  The pollers and streams are tasks of one asyncio loop in
a thread of the bench process; a poll is one keep-alive ``GET`` written and
parsed by hand (an HTTP client library would cost the bench more CPU than
the service's answer, on the same machine).

Figures of each phase: ``readings_per_s`` -- readings stored / acquisition
wall time (from the answer to ``POST /runs/{id}/start`` to the first poll
that sees the run completed); ``poll_p50_ms`` / ``poll_p99_ms`` /
``poll_max_ms`` -- latency of the polls during the acquisition (online
reconstructions included), with the p99 while an online reconstruction ran
and while the final table was made beside them; ``stream_lag_p50_ms`` /
``stream_lag_max_ms`` -- from a stored event's time to its arrival on a
stream (every stream must get every event of the run).  Targets: the loaded
run stores at least :data:`TARGET_READINGS_PER_S` readings/s and at least
:data:`TARGET_RATE_RATIO` of the unloaded run's rate, its poll p99 is at most
:data:`TARGET_POLL_P99_MS`, and no poll or stream fails.  The machine is
shared by the three processes, so the figures depend on the load (the load
average is recorded).
"""

from __future__ import annotations

import asyncio
import json
import os
import secrets
import shutil
import subprocess
import tempfile
import threading
import time
from pathlib import Path
from urllib.parse import urlsplit

from ..self_command import gonio_command
from . import common
from .service_report import TARGET_POLL_P99_MS, TARGET_RATE_RATIO, TARGET_READINGS_PER_S, render_markdown

NAME = "service"
DEFAULT_MATERIAL = "glossy-plastic"
DEFAULT_RATE = 0.05
DEFAULT_POLLERS = 50
DEFAULT_STREAMS = 50
DEFAULT_INTERVAL = 0.1
#: Unloaded-then-loaded pairs measured; the verdicts are on their medians.
DEFAULT_PAIRS = 3
#: Pollers of the unloaded run (its latency figures come from them).
UNLOADED_POLLERS = 1
START_TIMEOUT = 90.0
RUN_TIMEOUT = 1800.0
#: Seconds the streams get, after the final table, to deliver its event.
STREAM_GRACE_S = 10.0


def percentile(values, q):
    """The ``q`` quantile (0..1) of ``values`` by the nearest-rank rule; None when empty."""
    values = sorted(values)
    if not values:
        return None
    rank = min(len(values) - 1, max(0, int(round(q * len(values) + 0.5)) - 1))
    return values[rank]


async def _read_response(reader):
    """Status of one HTTP/1.1 answer with a ``Content-Length`` (its body is read and dropped)."""
    parts = (await reader.readline()).split()
    if len(parts) < 2 or not parts[0].startswith(b"HTTP/"):
        raise ValueError("not an HTTP answer")
    length = 0
    while True:
        line = await reader.readline()
        if line in (b"\r\n", b"\n", b""):
            break
        name, _, value = line.partition(b":")
        if name.strip().lower() == b"content-length":
            length = int(value)
    await reader.readexactly(length)
    return int(parts[1])


class _Load(threading.Thread):
    """``pollers`` pollers and ``streams`` event streams as tasks of one asyncio loop in a thread of their own.

    One thread, not one per client: threads of this process would wait for
    each other's GIL after every answer, which adds milliseconds to the
    latency measured that the service has nothing to do with.
    """

    def __init__(self, url, run_id, pollers, interval, streams):
        super().__init__(daemon=True)
        self.url, self.run_id, self.pollers, self.interval = url, run_id, pollers, interval
        self.samples = []  # (monotonic start, seconds, status)
        paths = (f"/runs/{run_id}/events/stream", "/events")
        self.streams = [{"path": paths[i % 2], "status": None, "errors": 0, "ids": set(), "lags": [],
                         "progress": 0, "final": False} for i in range(streams)]
        self._stopping = None
        self._loop = None
        self._tasks = []
        self._waiting = pollers + streams
        self.ready = threading.Event()
        self.failure = None

    def run(self):
        try:
            asyncio.run(self._main())
        except BaseException as error:  # reported by the bench
            self.failure = error
            self.ready.set()

    def _one_ready(self):
        self._waiting -= 1
        if self._waiting <= 0:
            self.ready.set()

    async def _poll(self):
        parts = urlsplit(self.url)
        request = f"GET /runs/{self.run_id} HTTP/1.1\r\nHost: {parts.netloc}\r\n\r\n".encode()
        reader, writer = await asyncio.open_connection(parts.hostname, parts.port)
        self._one_ready()
        try:
            while not self._stopping.is_set():
                t0 = time.monotonic()
                status = None
                try:
                    if writer is None:
                        reader, writer = await asyncio.open_connection(parts.hostname, parts.port)
                    writer.write(request)
                    status = await _read_response(reader)
                except (OSError, ValueError, asyncio.IncompleteReadError):
                    if writer is not None:
                        writer.close()
                    reader = writer = None
                self.samples.append((t0, time.monotonic() - t0, status))
                if self.interval:
                    try:
                        await asyncio.wait_for(self._stopping.wait(), self.interval)
                    except TimeoutError:
                        pass
        finally:
            if writer is not None:
                writer.close()

    def _dispatch(self, stats, event):
        if event.get("event") == "progress":
            stats["progress"] += 1
            return
        if "id" not in event or "data" not in event:
            return
        data = json.loads(event["data"])
        stats["lags"].append(time.time() - data["time"])
        stats["ids"].add(data["id"])
        if data.get("kind") == "reconstruction" and data.get("run_id") == self.run_id:
            stats["final"] = True

    async def _stream(self, http, stats):
        import httpx

        first = True
        try:
            async with http.stream("GET", stats["path"]) as response:
                stats["status"] = response.status_code
                event = {}
                async for line in response.aiter_lines():
                    if first:
                        first = False
                        self._one_ready()
                    if not line:
                        if event:
                            self._dispatch(stats, event)
                        event = {}
                    elif not line.startswith(":"):
                        field, _, value = line.partition(":")
                        event[field] = value[1:] if value.startswith(" ") else value
        except httpx.HTTPError:
            stats["errors"] += 1
        finally:
            if first:
                self._one_ready()

    async def _main(self):
        import httpx

        self._loop = asyncio.get_running_loop()
        self._stopping = asyncio.Event()
        if not self.pollers and not self.streams:
            self.ready.set()
        limits = httpx.Limits(max_connections=max(1, len(self.streams)))
        timeout = httpx.Timeout(30.0, read=120.0)
        async with httpx.AsyncClient(base_url=self.url, timeout=timeout, limits=limits) as http:
            self._tasks = [asyncio.create_task(self._poll()) for _ in range(self.pollers)]
            self._tasks += [asyncio.create_task(self._stream(http, stats)) for stats in self.streams]
            results = await asyncio.gather(*self._tasks, return_exceptions=True)
        for result in results:
            if isinstance(result, Exception):
                raise result

    def _stop_all(self):
        self._stopping.set()
        for task in self._tasks[self.pollers:]:
            task.cancel()

    def stop(self):
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._stop_all)
        self.join(30)


def _start_server(db, token, materials_dir=None):
    from ..api.server import LISTENING

    env = dict(os.environ, GONIO_TOKEN=token)
    folder = () if materials_dir is None else ("--materials", materials_dir)
    proc = subprocess.Popen(gonio_command("serve", "--db", db, "--port", 0, *folder),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, text=True)
    lines = []
    deadline = time.monotonic() + START_TIMEOUT
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        if line.startswith(LISTENING):
            threading.Thread(target=proc.stdout.read, daemon=True).start()  # never block the server on a pipe
            return proc, line[len(LISTENING):].split()[0]
    proc.kill()
    raise common.BenchError("gonio serve did not start: " + "".join(lines[-5:]).strip())


class _SimulatorProcess:
    """The pid of the simulator the service launched for the bench (``GET /devices`` shows it with the token)."""

    def __init__(self, pid):
        if not isinstance(pid, int):
            raise common.BenchError(f"the service's simulator device has no pid ({pid!r}): did it start?")
        self.pid = pid


def _checked(response, what):
    if response.status_code >= 400:
        raise common.BenchError(f"{what} failed: HTTP {response.status_code} {response.text[:300]}")
    return response.json()


def _cpu_seconds(pid):
    """User + system CPU seconds of process ``pid`` so far (Linux ``/proc``); None elsewhere."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def _share(before, after, seconds):
    """CPU used between two readings of :func:`_cpu_seconds`, as a share of one core."""
    return None if before is None or after is None or seconds <= 0 else (after - before) / seconds


def _load_average():
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def _ms(values, q):
    value = percentile(values, q)
    return None if value is None else 1000 * value


def _stream_figures(load, events):
    """The streams' figures: failures, events missed, lag of stored events, progress events per stream."""
    expected = {e["id"] for e in events}
    lags = [lag for s in load.streams for lag in s["lags"]]
    failed = sum(1 for s in load.streams if s["errors"] or s["status"] != 200)
    missed = sum(len(expected - s["ids"]) for s in load.streams)
    return {"streams_failed": failed, "stream_events": sum(len(s["ids"]) for s in load.streams),
            "stream_events_missed": missed, "stream_progress_events": sum(s["progress"] for s in load.streams),
            "stream_lag_p50_ms": _ms(lags, 0.50), "stream_lag_max_ms": _ms(lags, 1.0)}


def measure(material=DEFAULT_MATERIAL, rate=DEFAULT_RATE, pollers=DEFAULT_POLLERS, interval=DEFAULT_INTERVAL,
            streams=DEFAULT_STREAMS, seed=0) -> dict:
    """One run under ``pollers`` pollers and ``streams`` event streams; its figures (module docstring)."""
    import httpx


    folder = Path(tempfile.mkdtemp(prefix="gonio-bench-service-"))
    token = secrets.token_urlsafe(24)
    server = load = None
    load_average = _load_average()
    # a table is served from its folder (gonio serve --materials), named by its file name
    table = Path(material) if str(material).endswith(".binary") else None
    name = material if table is None else table.name
    try:
        server, url = _start_server(folder / "bench.sqlite", token, None if table is None else table.parent)
        with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=300.0) as http:
            t = time.monotonic()
            plan = _checked(http.post("/plans", json={"rate": rate, "seed": seed}), "POST /plans")
            plan_seconds = time.monotonic() - t
            device = _checked(http.post("/devices", json={"simulator": {"material": name, "noise": True,
                                                                        "speed": 0}}), "POST /devices")
            sim = _SimulatorProcess(device["pid"])
            run = _checked(http.post("/runs", json={"plan_id": plan["id"], "device_id": device["id"],
                                                    "reference": name}), "POST /runs")
            run_id = run["id"]
            load = _Load(url, run_id, pollers, interval, streams)
            load.start()
            load.ready.wait(60)
            if load.failure is not None:
                raise common.BenchError(f"the pollers and streams could not connect: {load.failure!r}")
            time.sleep(0.5)  # every client connected and idle
            cpu_start = _cpu_seconds(server.pid), _cpu_seconds(sim.pid), _cpu_seconds(os.getpid())
            _checked(http.post(f"/runs/{run_id}/start"), "POST /runs/{id}/start")
            t_start = time.monotonic()
            t_acquired = None
            deadline = t_start + RUN_TIMEOUT
            while time.monotonic() < deadline:
                view = _checked(http.get(f"/runs/{run_id}"), "GET /runs/{id}")
                if t_acquired is None and view["state"] != "running":
                    t_acquired = time.monotonic()
                    cpu_end = _cpu_seconds(server.pid), _cpu_seconds(sim.pid), _cpu_seconds(os.getpid())
                    if view["state"] != "completed":
                        raise common.BenchError(f"the run ended {view['state']}: {view['reason']}")
                if t_acquired is not None and (view["estimate"] or {}).get("final"):
                    break
                time.sleep(0.1)
            else:
                raise common.BenchError(f"the run did not finish within {RUN_TIMEOUT:g} s")
            t_final = time.monotonic()
            grace = t_final + STREAM_GRACE_S
            while time.monotonic() < grace and not all(s["final"] for s in load.streams):
                time.sleep(0.05)
            load.stop()
            events = _checked(http.get(f"/runs/{run_id}/events", params={"limit": 10000}), "GET events")["events"]
        # online reconstruction intervals, on this clock: an estimate event's time is when it ended
        offset = time.time() - time.monotonic()
        busy = [(e["data"]["time"] - offset - e["data"]["seconds"], e["data"]["time"] - offset)
                for e in events if e["kind"] == "estimate" and e["data"].get("seconds") is not None]
        samples = list(load.samples)
        acquiring = [s[1] for s in samples if t_start <= s[0] <= t_acquired]
        reconstructing = [s[1] for s in samples if t_start <= s[0] <= t_acquired
                          and any(a <= s[0] <= b for a, b in busy)]
        finishing = [s[1] for s in samples if t_acquired < s[0] <= t_final]
        readings = view["progress"]["done"]
        seconds = t_acquired - t_start
        return {
            "pollers": pollers, "streams": streams, "load_average_at_start": load_average,
            "readings": readings, "planned": plan["entries"], "acquisition_seconds": seconds,
            "readings_per_s": readings / seconds if seconds > 0 else None,
            "plan_seconds": plan_seconds, "final_seconds": t_final - t_acquired,
            # shares of one core during the acquisition: the service, the simulator, this bench (its clients)
            **{f"cpu_{who}": _share(a, b, seconds)
               for who, a, b in zip(("service", "simulator", "bench"), cpu_start, cpu_end, strict=True)},
            "polls": len(samples), "polls_acquiring": len(acquiring),
            "poll_failures": sum(1 for s in samples if s[2] != 200),
            "poll_p50_ms": _ms(acquiring, 0.50), "poll_p99_ms": _ms(acquiring, 0.99),
            "poll_max_ms": _ms(acquiring, 1.0),
            "polls_reconstructing": len(reconstructing), "poll_p99_reconstructing_ms": _ms(reconstructing, 0.99),
            "polls_final": len(finishing), "poll_p99_final_ms": _ms(finishing, 0.99),
            **_stream_figures(load, events),
            "online_reconstructions": len(busy),
            "online_reconstruction_seconds": sum(b - a for a, b in busy),
            "metrics": view.get("metrics"), "error_estimate": (view.get("estimate") or {}).get("error_estimate"),
        }
    finally:
        if load is not None and load.is_alive():
            load.stop()
        if server is not None and server.poll() is None:
            server.terminate()
            try:
                server.wait(60)
            except subprocess.TimeoutExpired:
                server.kill()
        shutil.rmtree(folder, ignore_errors=True)  # the service stopped its simulator as it ended


def verdicts(unloaded, loaded) -> dict:
    """The targets' verdicts from the two runs' figures."""
    ratio = None
    if unloaded["readings_per_s"] and loaded["readings_per_s"] is not None:
        ratio = loaded["readings_per_s"] / unloaded["readings_per_s"]
    p99 = loaded["poll_p99_ms"]
    result = {
        "rate_ratio": ratio,
        "readings_passed": all(r["readings_per_s"] is not None and r["readings_per_s"] >= TARGET_READINGS_PER_S
                               for r in (unloaded, loaded)),
        "poll_passed": p99 is not None and p99 <= TARGET_POLL_P99_MS and loaded["poll_failures"] == 0,
        "ratio_passed": ratio is not None and ratio >= TARGET_RATE_RATIO,
        "streams_passed": loaded["streams_failed"] == 0 and loaded["stream_events_missed"] == 0,
    }
    result["target_f_passed"] = result["poll_passed"] and result["ratio_passed"]
    result["target_passed"] = all(result[k] for k in ("readings_passed", "poll_passed", "ratio_passed",
                                                      "streams_passed"))
    return result


def run(*, material=DEFAULT_MATERIAL, rate=DEFAULT_RATE, pollers=DEFAULT_POLLERS, interval=DEFAULT_INTERVAL,
        streams=DEFAULT_STREAMS, pairs=DEFAULT_PAIRS, out=common.DEFAULT_OUT, command="gonio bench service",
        measurer=None) -> dict:
    """Measure ``pairs`` times an unloaded run then a loaded one; write ``service.json`` / ``service.md``.

    The verdicts are taken on the medians over the pairs (each pair's rate
    ratio compares two runs minutes apart, on the same machine load); the
    detailed figures shown are those of the pair with the median ratio.
    """
    measurer = measure if measurer is None else measurer
    header = common.machine_header(command, material=material, rate=rate, pollers=pollers, streams=streams,
                                   poll_interval_s=interval, pairs=pairs, load_average_at_start=_load_average())
    measured = []
    for _ in range(pairs):
        unloaded = measurer(material=material, rate=rate, pollers=UNLOADED_POLLERS, interval=interval, streams=0)
        loaded = measurer(material=material, rate=rate, pollers=pollers, interval=interval, streams=streams)
        measured.append({"unloaded": unloaded, "loaded": loaded, **verdicts(unloaded, loaded)})
    header["load_average_at_end"] = _load_average()
    ratios = [pair["rate_ratio"] if pair["rate_ratio"] is not None else 0.0 for pair in measured]
    middle = measured[sorted(range(len(measured)), key=ratios.__getitem__)[(len(measured) - 1) // 2]]
    medians = {
        "rate_ratio": common.median(ratios),
        "unloaded_readings_per_s": common.median([p["unloaded"]["readings_per_s"] or 0.0 for p in measured]),
        "loaded_readings_per_s": common.median([p["loaded"]["readings_per_s"] or 0.0 for p in measured]),
        "loaded_poll_p99_ms": common.median([p["loaded"]["poll_p99_ms"] or float("inf") for p in measured]),
    }
    data = {"bench": NAME, "runs": [header],
            "targets": {"readings_per_s": TARGET_READINGS_PER_S, "poll_p99_ms": TARGET_POLL_P99_MS,
                        "rate_ratio": TARGET_RATE_RATIO},
            "material": material, "rate": rate, "seed": 0, "interval_s": interval,
            "unloaded": middle["unloaded"], "loaded": middle["loaded"],
            "pairs": [{"unloaded_readings_per_s": p["unloaded"]["readings_per_s"],
                       "loaded_readings_per_s": p["loaded"]["readings_per_s"], "rate_ratio": p["rate_ratio"],
                       "loaded_poll_p99_ms": p["loaded"]["poll_p99_ms"],
                       "unloaded_load_average": p["unloaded"].get("load_average_at_start"),
                       "loaded_load_average": p["loaded"].get("load_average_at_start")} for p in measured],
            "medians": medians, **median_verdicts(measured, medians)}
    common.ResultFiles(out, NAME).write(data, render_markdown(data))
    return data


def median_verdicts(measured, medians) -> dict:
    """The targets' verdicts on the medians over the pairs (streams and polls: no failure in any pair)."""
    result = {
        "rate_ratio": medians["rate_ratio"],
        "readings_passed": min(medians["unloaded_readings_per_s"],
                               medians["loaded_readings_per_s"]) >= TARGET_READINGS_PER_S,
        "poll_passed": medians["loaded_poll_p99_ms"] <= TARGET_POLL_P99_MS
        and all(p["loaded"]["poll_failures"] == 0 for p in measured),
        "ratio_passed": medians["rate_ratio"] >= TARGET_RATE_RATIO,
        "streams_passed": all(p["streams_passed"] for p in measured),
    }
    result["target_f_passed"] = result["poll_passed"] and result["ratio_passed"]
    result["target_passed"] = all(result[k] for k in ("readings_passed", "poll_passed", "ratio_passed",
                                                      "streams_passed"))
    return result


__all__ = ["measure", "median_verdicts", "percentile", "run", "verdicts"]
