"""What the run engine keeps about a run while its thread lives: the requests, the counters, the progress.

One :class:`LiveRun` per run thread.  The control API (pause, resume,
abort, shutdown) sets its request flags under ``condition``; the run's
thread reads them between steps and changes ``state``; ``finished`` is set
once the thread has stored the run's end state and let go of the device::

    live = LiveRun(run_id, device, planned=400, done=0)
    with live.condition:
        live.pause_requested = True
        live.condition.notify_all()
    live_progress(live)  # {"run_id", "state", "done", "planned", "readings_per_s", "eta_s", ...}
"""

from __future__ import annotations

import collections
import threading
import time

from .states import RunState

__all__ = ["LiveRun", "RATE_WINDOW", "live_progress"]

#: Readings per second are measured over this many recent readings.
RATE_WINDOW = 200


class LiveRun:
    """The live state of one run: its requests (under ``condition``), its state and its counters."""

    def __init__(self, run_id, device, planned, done):
        self.run_id = run_id
        self.device_name = device
        self.planned = planned
        self.done = done
        self.state = RunState.RUNNING
        self.pause_requested = False
        self.abort_requested = False
        #: The reason an abort gives (None: "aborted by the user").
        self.abort_reason = None
        #: The abort request is the service shutting down: the run ends interrupted, not aborted.
        self.shutting_down = False
        self.condition = threading.Condition()
        self.thread = None
        self.started = time.time()
        self.times = collections.deque(maxlen=RATE_WINDOW)
        self.session_readings = 0
        self.saturation_retries = 0
        self.saturated_readings = 0
        #: Readings with a channel at or below dark (stored as measured: reflectance <= 0 there).
        self.dim_readings = 0
        self.calibrations = 0
        #: The session's :class:`~gonio.acquisition.exposure.ExposurePolicy` (its counters), once measuring.
        self.exposure_policy = None
        self.finished = threading.Event()

    def count_reading(self):
        """One more reading committed (its time goes into the rate)."""
        self.done += 1
        self.session_readings += 1
        self.times.append(time.monotonic())


def live_progress(live):
    """``{"run_id", "state", "done", "planned", "fraction", "readings_per_s", "eta_s", ...}`` of a live run.

    ``readings_per_s`` is over the last :data:`RATE_WINDOW` readings of
    this session (None before two); ``eta_s`` the remaining readings at
    that rate (0 once done, None while unknown).
    """
    times = list(live.times)
    rate = None
    if len(times) >= 2 and times[-1] > times[0]:
        rate = (len(times) - 1) / (times[-1] - times[0])
    remaining = max(live.planned - live.done, 0)
    eta = 0.0 if remaining == 0 else (remaining / rate if rate else None)
    return {"run_id": live.run_id, "state": live.state, "done": live.done, "planned": live.planned,
            "fraction": live.done / live.planned if live.planned else 1.0, "readings_per_s": rate,
            "eta_s": eta, "session_readings": live.session_readings,
            "saturation_retries": live.saturation_retries, "saturated_readings": live.saturated_readings,
            "dim_readings": live.dim_readings, "calibrations": live.calibrations,
            "elapsed_s": time.time() - live.started,
            "exposures": None if live.exposure_policy is None else live.exposure_policy.counters()}
