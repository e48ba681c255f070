"""Background work that leaves the CPU to the acquisition: one core and a lower priority for a thread or a process.

The online reconstruction runs its intermediate solves this way while a
run is measuring, so the rig's exchanges are never starved: in a worker
process lowered by :func:`background_process` (so it never holds the
service's GIL either), or, where that process cannot run, in its own
thread::

    from gonio.acquisition.background import background

    with background():       # this thread only: one CPU, nice + BACKGROUND_NICE
        table = reconstruct(cells, values)
"""

from __future__ import annotations

import contextlib
import os
import threading

__all__ = ["BACKGROUND_NICE", "background", "background_process"]

#: How much the background work's thread is niced.
BACKGROUND_NICE = 10


@contextlib.contextmanager
def background():
    """Run the calling thread's work in the background: one CPU and ``nice`` + 10, both restored after.

    On Linux affinity and nice are per thread, so only this thread is
    affected (``scipy.fft`` follows the thread's affinity for its worker
    count).  Restoring the priority needs the right to raise it again; without
    it the thread stays niced.  Elsewhere a no-op.
    """
    saved_cpus = saved_nice = None
    tid = threading.get_native_id()
    try:
        cpus = os.sched_getaffinity(0)
        if len(cpus) > 1:
            os.sched_setaffinity(0, {max(cpus)})
            saved_cpus = cpus
    except (AttributeError, OSError):
        pass
    try:
        saved_nice = os.getpriority(os.PRIO_PROCESS, tid)
        os.setpriority(os.PRIO_PROCESS, tid, min(19, saved_nice + BACKGROUND_NICE))
    except (AttributeError, OSError):
        saved_nice = None
    try:
        yield
    finally:
        if saved_nice is not None:
            try:
                os.setpriority(os.PRIO_PROCESS, tid, saved_nice)
            except OSError:
                pass
        if saved_cpus is not None:
            try:
                os.sched_setaffinity(0, saved_cpus)
            except OSError:
                pass


def background_process():
    """Lower the whole calling process for good: one CPU and ``nice`` + 10 (a worker process's initializer)."""
    try:
        cpus = os.sched_getaffinity(0)
        if len(cpus) > 1:
            os.sched_setaffinity(0, {max(cpus)})
    except (AttributeError, OSError):
        pass
    try:
        os.nice(BACKGROUND_NICE)
    except (AttributeError, OSError):
        pass
