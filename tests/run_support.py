"""Helpers of the run tests (engine, writer, online reconstruction): a running run, waiting for a condition."""

from __future__ import annotations

import os
import signal
import subprocess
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


def kill_when_stored(command, store_path, run_id, count, env=None):
    """Start ``command`` (a ``gonio acquire`` of ``run_id``, the store's one writer) and SIGKILL it once
    ``count`` of the run's readings are committed, as a crash would; AssertionError if it ends before that."""
    from gonio.acquisition.store import Store

    child = subprocess.Popen([str(part) for part in command], env=env, stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE)
    try:
        with Store(store_path, read_only=True) as watcher:
            wait_for(lambda: (bool(watcher.list_runs()) and watcher.reading_count(run_id) >= count)
                     or child.poll() is not None)
        assert child.poll() is None, "the run ended before it could be killed: " + child.stderr.read().decode()
        os.kill(child.pid, signal.SIGKILL)
        child.wait()
    finally:
        if child.poll() is None:
            child.kill()
        child.stderr.close()
