"""Put a local simulator and the thread that talks to it on the same CPU.

A run talks to its rig in strict ping-pong: a request, then the reply,
three exchanges per reading.  Against a simulator process on the same
machine (``gonio sim --speed 0``), each exchange wakes the other side; when
the two sit on different CPUs, every wake-up of an idle CPU costs tens of
microseconds (on a virtual machine far more: the hypervisor must reschedule
the idle virtual CPU), and that latency, not the work, sets the pace.  On
one CPU the sleeping side is woken where the other just blocked: on the
2-core VM gonio is developed on, a run went from about 750 to 2,000
readings a second.  A real rig on a serial line gains nothing from this
and is never pinned.

::

    cpu = companion_cpu()                 # None: one usable CPU, or no affinity on this platform
    pin(simulator.pid, cpu)               # the simulator process
    pin(0, cpu)                           # the calling thread (Linux: 0 is the calling thread)

The other threads of the process (the reading writer, reconstructions, an
HTTP server) stay free to run on every CPU; a server calls
:func:`leave_companion_cpu` first, so that they all keep off the CPU the
run threads and simulators share.
"""

from __future__ import annotations

import os

__all__ = ["companion_cpu", "leave_companion_cpu", "pin"]


def companion_cpu():
    """The CPU a local simulator and its run thread share: the last this process may use; None if fewer than 2."""
    try:
        allowed = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # no affinity on this platform
        return None
    return allowed[-1] if len(allowed) >= 2 else None


def pin(pid, cpu):
    """Run process (or, with ``pid`` 0 on Linux, the calling thread) ``pid`` on ``cpu`` only; False if not done.

    ``cpu`` None does nothing.  A process that has exited, or a platform
    without CPU affinity, is not an error: the pinning only saves latency.
    """
    if cpu is None:
        return False
    try:
        os.sched_setaffinity(pid, {int(cpu)})
    except (AttributeError, OSError, ValueError):
        return False
    return True


def leave_companion_cpu():
    """Keep the calling thread, and the threads and processes it starts from now on, off :func:`companion_cpu`.

    For a process that serves while its run threads talk to local
    simulators (``gonio serve``): the HTTP event loop, the reading writers
    and the reconstructions then leave the companion CPU to the run threads
    and their simulators, which pin themselves there.  False (nothing done)
    with fewer than two usable CPUs.
    """
    cpu = companion_cpu()
    if cpu is None:
        return False
    try:
        os.sched_setaffinity(0, set(os.sched_getaffinity(0)) - {cpu})
    except (AttributeError, OSError, ValueError):
        return False
    return True
