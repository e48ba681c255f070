"""Helpers of the run tests (engine, writer, online reconstruction): a running run, waiting for a condition."""

from __future__ import annotations

import time

#: Seconds a test waits for something a run's threads do.
TIMEOUT = 60.0


def running_run(store, plan, device="socket://127.0.0.1:1"):
    """A new run of ``plan`` (the plan file's dict), stored and set ``running``, so it accepts readings."""
    run_id = store.create_run(store.add_plan(plan), device)
    store.set_state(run_id, "running")
    return run_id


def wait_for(predicate, timeout=TIMEOUT):
    """Return once ``predicate()`` is true; AssertionError after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError("timed out")
        time.sleep(0.01)
