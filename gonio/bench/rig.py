"""``gonio bench rig``: how many move + measure round trips per second ``SerialRig`` sustains.

A fresh simulator process (``gonio sim --speed 0``: moves and exposures take
no simulated time, so what is timed is the link, the protocol and the two
Python processes) is started for each transport, first over a TCP socket,
then over a pty.  The driver connects, homes, lights the lamp and then runs
``round_trips`` cycles of ``move_to`` (alternating between a few reachable
poses) followed by ``measure``.  Each cycle is at least three exchanges
(``MOVE``, one ``STATUS`` poll, ``MEAS``).  Target: at least 500 round trips
per second over the socket.

Results go to ``rig.json`` / ``rig.md`` with the machine header.
"""

from __future__ import annotations

import os
import time

from . import common
from .common import fmt, markdown_table

NAME = "rig"
DEFAULT_ROUND_TRIPS = 2000
DEFAULT_MATERIAL = "glossy-plastic"
TRANSPORTS = ("socket", "pty")
#: Round trips per second the socket transport must sustain.
TARGET = 500.0
#: Reachable poses of the reference rig (degrees: LA LE SA SE), visited in turn.
POSES_DEG = ((0.0, 30.0, 120.0, 30.0), (45.0, 20.0, -135.0, 40.0), (-90.0, 50.0, 60.0, 25.0),
             (170.0, 10.0, -10.0, 60.0))
EXPOSURE_MS = 10.0
WARMUP = 20


def time_transport(transport, round_trips=DEFAULT_ROUND_TRIPS, material=DEFAULT_MATERIAL,
                   exposure_ms=EXPOSURE_MS) -> dict:
    """Start a simulator on ``transport`` (``"socket"`` or ``"pty"``) and time the round trips."""
    from ..devices.base import Pose
    from ..devices.serial_rig import SerialRig
    from ..sim.launch import simulator

    if transport not in TRANSPORTS:
        raise common.BenchError(f"transport {transport!r} is unknown; choose from {', '.join(TRANSPORTS)}")
    poses = [Pose.from_degrees(p) for p in POSES_DEG]
    with simulator(material, "--speed", "0", pty=(transport == "pty")) as (_, url), SerialRig(url) as rig:
        info = rig.identify()
        rig.home()
        rig.set_lamp(True)
        for i in range(WARMUP):
            rig.move_to(poses[i % len(poses)])
            rig.measure(exposure_ms)
        before = dict(rig.stats)
        t0 = time.perf_counter()
        for i in range(round_trips):
            rig.move_to(poses[i % len(poses)])
            rig.measure(exposure_ms)
        seconds = time.perf_counter() - t0
        after = dict(rig.stats)
    events = {k: after.get(k, 0) - before.get(k, 0) for k in after}
    return {
        "transport": transport,
        "url": url,
        "rig": info,
        "round_trips": round_trips,
        "seconds": seconds,
        "round_trips_per_s": round_trips / seconds if seconds > 0 else None,
        "exchanges": events.get("requests", 0),
        "exchanges_per_round_trip": events.get("requests", 0) / round_trips,
        "mean_round_trip_ms": 1000 * seconds / round_trips,
        "retries": events.get("retries", 0),
        "reconnects": events.get("reconnects", 0),
    }


def run(*, round_trips=DEFAULT_ROUND_TRIPS, material=DEFAULT_MATERIAL, transports=TRANSPORTS,
        out=common.DEFAULT_OUT, command="gonio bench rig", timer=time_transport) -> dict:
    """Time every transport and write ``rig.json`` / ``rig.md``; returns the data."""
    if round_trips < 1:
        raise common.BenchError(f"--round-trips {round_trips}: need at least 1")
    files = common.ResultFiles(out, NAME)
    # the machine's load matters here: both processes need a core each, and the figures vary with it
    header = common.machine_header(command, round_trips=round_trips, material=material,
                                   load_average_at_start=" ".join(f"{x:.2f}" for x in os.getloadavg()))
    data = {"bench": "rig", "runs": [header],
            "config": {"round_trips": round_trips, "material": material, "transports": list(transports),
                       "poses_deg": [list(p) for p in POSES_DEG], "exposure_ms": EXPOSURE_MS,
                       "target_socket_round_trips_per_s": TARGET},
            "results": []}
    for transport in transports:
        data["results"].append(timer(transport, round_trips=round_trips, material=material))
        r = data["results"][-1]
        common.log(f"{transport}: {r['round_trips']} round trips in {r['seconds']:.2f} s = "
                   f"{r['round_trips_per_s']:.0f}/s")
        files.write(data, render_markdown(data))
    for transport in TRANSPORTS:
        data[f"{transport}_round_trips_per_s"] = rate(data, transport)
    socket_rate = data["socket_round_trips_per_s"]
    data["target_passed"] = None if socket_rate is None else socket_rate >= TARGET
    files.write(data, render_markdown(data))
    return data


def rate(data, transport):
    for r in data["results"]:
        if r["transport"] == transport:
            return r["round_trips_per_s"]
    return None


def render_markdown(data) -> str:
    config = data["config"]
    rows = [(r["transport"], r["round_trips"], fmt(r["seconds"], ".2f"), fmt(r["round_trips_per_s"], ".0f"),
             fmt(r["mean_round_trip_ms"], ".3f"), fmt(r["exchanges_per_round_trip"], ".2f"), r["retries"])
            for r in data["results"]]
    socket_rate = rate(data, "socket")
    verdict = common.verdict(None if socket_rate is None else socket_rate >= TARGET,
                             None if socket_rate is None else f"{socket_rate:.0f}/s")
    poses = "; ".join(" ".join(f"{a:g}" for a in p) for p in config["poses_deg"])
    return "\n".join([
        "# SerialRig round trips",
        "",
        common.header_markdown(data["runs"][-1], data["runs"]),
        "",
        f"A fresh `gonio sim --material {config['material']} --speed 0` per transport (moves and exposures take "
        "no simulated time: this times the link, the protocol and the two processes). After connect, home "
        f"and lamp on, {WARMUP} untimed warm-up cycles, then {config['round_trips']} timed cycles of "
        f"`move_to` (alternating poses, degrees LA LE SA SE: {poses}) and `measure({config['exposure_ms']:g} ms)`. "
        "An exchange is one request and its reply (MOVE, STATUS polls, MEAS).",
        "",
        markdown_table(["transport", "round trips", "seconds", "round trips / s", "ms / round trip",
                        "exchanges / round trip", "retries"], rows),
        "",
        f"Target: at least {TARGET:.0f} round trips / s over the socket: {verdict}.",
    ])
