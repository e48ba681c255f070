"""``gonio bench service``: readings per second end to end through the REST API, and how fast progress polls stay.

A real ``gonio serve`` process (uvicorn on a free loopback port, a fresh
store in a temporary folder) and a simulator process (``gonio sim --speed
0`` on a socket, so the rig takes no simulated time and what is timed is the
serial link, the engine, the store and the service) are started.  Through
the HTTP API the bench registers the simulator's port as a device, plans a
run at ``rate`` (5 %: about 44,000 readings), creates it with the material
as its reference and starts it; the service reconstructs online (every
fifth of the plan) while it measures.  Meanwhile ``pollers`` concurrent pollers (tasks of one
asyncio thread) poll ``GET /runs/{id}`` in a loop, ``interval`` seconds
apart each, timing every answer.

Figures: ``readings_per_s`` -- readings stored / acquisition wall time
(from the answer to ``POST /runs/{id}/start`` to the first poll that sees
the run completed); ``poll_p50_ms`` / ``poll_p99_ms`` -- latency of the
polls during the acquisition (online reconstructions included); the p99 of
the polls made while an online reconstruction was running and while the
final table was being made are reported beside it.  Targets:
:data:`TARGET_READINGS_PER_S` and :data:`TARGET_POLL_P99_MS`.  Polls come from this
process and the machine is shared by the three processes, so the figures
depend on the load (the load average is recorded).
"""

from __future__ import annotations

import os
import secrets
import shutil
import subprocess
import tempfile
import threading
import time
from pathlib import Path

from ..reconstruction.sampling import percent
from ..self_command import gonio_command
from . import common
from .common import fmt, markdown_table

NAME = "service"
DEFAULT_MATERIAL = "glossy-plastic"
DEFAULT_RATE = 0.05
DEFAULT_POLLERS = 4
DEFAULT_INTERVAL = 0.02
TARGET_READINGS_PER_S = 300.0
TARGET_POLL_P99_MS = 50.0
START_TIMEOUT = 90.0
RUN_TIMEOUT = 1800.0


def percentile(values, q):
    """The ``q`` quantile (0..1) of ``values`` by the nearest-rank rule; None when empty."""
    values = sorted(values)
    if not values:
        return None
    rank = min(len(values) - 1, max(0, int(round(q * len(values) + 0.5)) - 1))
    return values[rank]


class _Pollers(threading.Thread):
    """``count`` pollers as tasks of one asyncio loop in a thread of their own.

    One thread, not one per poller: threads of this process would wait for
    each other's GIL after every answer, which adds milliseconds to the
    latency measured that the service has nothing to do with.
    """

    def __init__(self, url, run_id, count, interval):
        super().__init__(daemon=True)
        self.url, self.run_id, self.count, self.interval = url, run_id, count, interval
        self.samples = []  # (monotonic start, seconds, status)
        self._stopping = None
        self._loop = None
        self.ready = threading.Event()

    def run(self):
        import asyncio

        asyncio.run(self._main())

    async def _main(self):
        import asyncio

        import httpx

        self._loop = asyncio.get_running_loop()
        self._stopping = asyncio.Event()
        limits = httpx.Limits(max_connections=self.count, max_keepalive_connections=self.count)
        async with httpx.AsyncClient(base_url=self.url, timeout=30.0, limits=limits) as http:
            async def poll():
                while not self._stopping.is_set():
                    t0 = time.monotonic()
                    try:
                        status = (await http.get(f"/runs/{self.run_id}")).status_code
                    except httpx.HTTPError:
                        status = None
                    self.samples.append((t0, time.monotonic() - t0, status))
                    if self.interval:
                        try:
                            await asyncio.wait_for(self._stopping.wait(), self.interval)
                        except TimeoutError:
                            pass

            tasks = [asyncio.create_task(poll()) for _ in range(self.count)]
            self.ready.set()
            await asyncio.gather(*tasks)

    def stop(self):
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._stopping.set)
        self.join(30)


def _start_server(db, token):
    from ..api.server import LISTENING

    env = dict(os.environ, GONIO_TOKEN=token)
    proc = subprocess.Popen(gonio_command("serve", "--db", db, "--port", 0),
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


def _checked(response, what):
    if response.status_code >= 400:
        raise common.BenchError(f"{what} failed: HTTP {response.status_code} {response.text[:300]}")
    return response.json()


def measure(material=DEFAULT_MATERIAL, rate=DEFAULT_RATE, pollers=DEFAULT_POLLERS, interval=DEFAULT_INTERVAL,
            seed=0) -> dict:
    """Run the bench once; the figures (see the module docstring)."""
    import httpx

    from ..sim.launch import start_simulator, stop_simulator

    folder = Path(tempfile.mkdtemp(prefix="gonio-bench-service-"))
    token = secrets.token_urlsafe(24)
    sim = server = None
    try:
        holder = {}
        sim_thread = threading.Thread(target=lambda: holder.update(sim=start_simulator(material, "--speed", "0")),
                                      daemon=True)
        sim_thread.start()
        server, url = _start_server(folder / "bench.sqlite", token)
        sim_thread.join(START_TIMEOUT)
        if "sim" not in holder:
            raise common.BenchError("the simulator did not start")
        sim, sim_url = holder["sim"]
        with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=300.0) as http:
            t = time.monotonic()
            plan = _checked(http.post("/plans", json={"rate": rate, "seed": seed}), "POST /plans")
            plan_seconds = time.monotonic() - t
            device = _checked(http.post("/devices", json={"url": sim_url}), "POST /devices")
            run = _checked(http.post("/runs", json={"plan_id": plan["id"], "device_id": device["id"],
                                                    "reference": material}), "POST /runs")
            run_id = run["id"]
            polling = _Pollers(url, run_id, pollers, interval)
            polling.start()
            polling.ready.wait(30)
            time.sleep(0.5)  # pollers connected
            _checked(http.post(f"/runs/{run_id}/start"), "POST /runs/{id}/start")
            t_start = time.monotonic()
            t_acquired = None
            deadline = t_start + RUN_TIMEOUT
            while time.monotonic() < deadline:
                view = _checked(http.get(f"/runs/{run_id}"), "GET /runs/{id}")
                if t_acquired is None and view["state"] != "running":
                    t_acquired = time.monotonic()
                    if view["state"] != "completed":
                        raise common.BenchError(f"the run ended {view['state']}: {view['reason']}")
                if t_acquired is not None and (view["estimate"] or {}).get("final"):
                    break
                time.sleep(0.1)
            else:
                raise common.BenchError(f"the run did not finish within {RUN_TIMEOUT:g} s")
            t_final = time.monotonic()
            polling.stop()
            events = _checked(http.get(f"/runs/{run_id}/events", params={"limit": 10000}), "GET events")["events"]
        # online reconstruction intervals, on this clock: an estimate event's time is when it ended
        offset = time.time() - time.monotonic()
        busy = [(e["data"]["time"] - offset - e["data"]["seconds"], e["data"]["time"] - offset)
                for e in events if e["kind"] == "estimate" and e["data"].get("seconds") is not None]
        samples = list(polling.samples)
        acquiring = [s[1] for s in samples if t_start <= s[0] <= t_acquired]
        reconstructing = [s[1] for s in samples if t_start <= s[0] <= t_acquired
                          and any(a <= s[0] <= b for a, b in busy)]
        finishing = [s[1] for s in samples if t_acquired < s[0] <= t_final]
        failures = sum(1 for s in samples if s[2] != 200)
        readings = view["progress"]["done"]
        seconds = t_acquired - t_start

        def ms(values, q):
            value = percentile(values, q)
            return None if value is None else 1000 * value

        return {
            "material": material, "rate": rate, "seed": seed, "pollers": pollers, "interval_s": interval,
            "readings": readings, "planned": plan["entries"], "acquisition_seconds": seconds,
            "readings_per_s": readings / seconds if seconds > 0 else None,
            "plan_seconds": plan_seconds, "final_seconds": t_final - t_acquired,
            "polls": len(samples), "polls_acquiring": len(acquiring), "poll_failures": failures,
            "poll_p50_ms": ms(acquiring, 0.50), "poll_p99_ms": ms(acquiring, 0.99),
            "poll_max_ms": ms(acquiring, 1.0),
            "polls_reconstructing": len(reconstructing), "poll_p99_reconstructing_ms": ms(reconstructing, 0.99),
            "polls_final": len(finishing), "poll_p99_final_ms": ms(finishing, 0.99),
            "online_reconstructions": len(busy),
            "online_reconstruction_seconds": sum(b - a for a, b in busy),
            "metrics": view.get("metrics"), "error_estimate": (view.get("estimate") or {}).get("error_estimate"),
        }
    finally:
        if server is not None and server.poll() is None:
            server.terminate()
            try:
                server.wait(60)
            except subprocess.TimeoutExpired:
                server.kill()
        if sim is not None:
            stop_simulator(sim)
        shutil.rmtree(folder, ignore_errors=True)


def run(*, material=DEFAULT_MATERIAL, rate=DEFAULT_RATE, pollers=DEFAULT_POLLERS, interval=DEFAULT_INTERVAL,
        out=common.DEFAULT_OUT, command="gonio bench service") -> dict:
    """Measure and write ``service.json`` / ``service.md``; returns the data."""
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    header = common.machine_header(command, material=material, rate=rate, pollers=pollers, poll_interval_s=interval,
                                   load_average_at_start=load)
    result = measure(material=material, rate=rate, pollers=pollers, interval=interval)
    header["load_average_at_end"] = " ".join(f"{x:.2f}" for x in os.getloadavg())
    per_s, p99 = result["readings_per_s"], result["poll_p99_ms"]
    result["readings_passed"] = per_s is not None and per_s >= TARGET_READINGS_PER_S
    result["poll_passed"] = p99 is not None and p99 < TARGET_POLL_P99_MS and result["poll_failures"] == 0
    result["target_passed"] = result["readings_passed"] and result["poll_passed"]
    data = {"bench": NAME, "runs": [header], "targets": {"readings_per_s": TARGET_READINGS_PER_S,
                                                         "poll_p99_ms": TARGET_POLL_P99_MS}, **result}
    common.ResultFiles(out, NAME).write(data, render_markdown(data))
    return data


def render_markdown(data) -> str:
    def verdict(passed):
        return "**PASS**" if passed else "**FAIL**"

    metrics = data.get("metrics") or {}
    rows = [
        ("readings stored / s (end to end)", fmt(data["readings_per_s"], ".0f"),
         f">= {TARGET_READINGS_PER_S:.0f}", verdict(data["readings_passed"])),
        ("poll p50 during acquisition (ms)", fmt(data["poll_p50_ms"], ".1f"), "", ""),
        ("poll p99 during acquisition (ms)", fmt(data["poll_p99_ms"], ".1f"), f"< {TARGET_POLL_P99_MS:.0f}",
         verdict(data["poll_passed"])),
        ("poll p99 while an online reconstruction ran (ms)", fmt(data["poll_p99_reconstructing_ms"], ".1f"), "", ""),
        ("poll p99 while the final table was made (ms)", fmt(data["poll_p99_final_ms"], ".1f"), "", ""),
        ("slowest poll during acquisition (ms)", fmt(data["poll_max_ms"], ".1f"), "", ""),
    ]
    return "\n".join([
        "# The REST service under load",
        "",
        common.header_markdown(data["runs"][-1], data["runs"]),
        "",
        f"A `gonio serve` process and a `gonio sim --material {data['material']} --speed 0` process on a socket; "
        f"through the HTTP API a {percent(data['rate'])} plan ({data['planned']:,} entries, planned in "
        f"{data['plan_seconds']:.1f} s), the simulator's port as the device, a run with the material as its "
        f"reference, started; the service reconstructs online while it measures "
        f"({data['online_reconstructions']} online reconstructions, {data['online_reconstruction_seconds']:.1f} s "
        f"in all). {data['pollers']} concurrent pollers in the bench process poll `GET /runs/{{id}}` in a loop, "
        f"{data['interval_s'] * 1000:g} ms apart each: {data['polls_acquiring']:,} polls during the acquisition "
        f"({data['polls_reconstructing']:,} of them while an online reconstruction ran), "
        f"{data['poll_failures']} failed.",
        "",
        f"Acquisition: {data['readings']:,} readings in {data['acquisition_seconds']:.1f} s; final table "
        f"{data['final_seconds']:.1f} s later. Final table against the truth: render PSNR "
        f"{fmt(metrics.get('render_psnr'))} dB, paper PSNR {fmt(metrics.get('paper_psnr'))} dB, log RMSE "
        f"{fmt(metrics.get('log_rmse'), '.4f')}.",
        "",
        markdown_table(["figure", "value", "target", ""], rows),
        "",
        f"All targets: {verdict(data['target_passed'])}",
    ])


__all__ = ["measure", "percentile", "render_markdown", "run"]
