"""The online workers at the interpreter's exit: each is stopped and joined before finalisation.

The workers of :class:`~gonio.acquisition.online.OnlineReconstruction` are
daemon threads (a forgotten one never holds a process open), but one still
inside a solve when the interpreter finalises is frozen inside scipy's C++
FFT thread pool, and the C++ runtime then aborts the process (``terminate
called without an active exception``): ``gonio serve`` stopped while a
final table was being made ended by SIGABRT.  :func:`watch` a started
worker; at exit every watched one is stopped and joined, after the
program's own shutdown.  An idle worker ends at once; one in a solve ends
with it, or with the error of a thread pool already shut down, which is
then no failure of the run (its readings are stored, and the service makes
a missing final table at its next start): :func:`report_failure` logs it so.
"""

from __future__ import annotations

import atexit
import logging
import threading
import weakref

log = logging.getLogger("gonio.acquisition.online")

#: Started workers not yet collected.
_LIVE = weakref.WeakSet()
#: How long the exit waits for each worker's reconstruction in progress.
EXIT_WAIT_S = 60.0
_exiting = threading.Event()


def watch(online):
    """Stop and join ``online`` (a started OnlineReconstruction) at the interpreter's exit."""
    _LIVE.add(online)


def report_failure(run_id):
    """Log the failure of run ``run_id``'s worker (in its ``except``): an error, or an end by the exit."""
    if _exiting.is_set():
        log.info("online reconstruction of run %s ended by the exit; a missing final table is made again when "
                 "the run is next opened", run_id)
    else:
        log.exception("online reconstruction of run %s failed", run_id)


@atexit.register
def _stop_at_exit():
    _exiting.set()
    for online in list(_LIVE):
        try:
            online.stop(timeout=EXIT_WAIT_S)
        except Exception:  # never let one worker keep the others from stopping
            log.exception("could not stop the online reconstruction of run %s at exit", online.run_id)
