"""The online reconstruction's previews in a worker process, so they never hold the service's GIL.

A preview (the cold ``fast`` solve cut to :data:`PREVIEW_SETTINGS`) is
numpy and scipy work whose Python steps take the GIL thousands of times a
second; in the service's process that delays every progress poll and every
serial exchange of the run threads.  :func:`solve_in_background` sends the
readings to one long-lived worker process (``python -P -m
gonio.acquisition.preview_worker``, started on first use, shared by every
run, one preview at a time) that runs on one CPU at ``nice`` + 10
(:func:`~gonio.acquisition.background.background_process`) and sends the
estimate back::

    estimate, eps = solve_in_background(cells, values)   # the same as solve_preview(cells, values)
    estimate, eps = solve_in_background(cells, values, sigma=sigma)   # readings weighed by their sd

Requests and answers are pickles on the worker's stdin and stdout (the
worker is this same gonio: nothing else writes to it).  The worker ends
when its stdin closes, i.e. with the process that started it, whatever the
way that one ends.  If it cannot be started or dies, the preview runs in
the calling thread under :func:`~gonio.acquisition.background.background`
and a new worker is started for the next one.
"""

from __future__ import annotations

import logging
import pickle
import subprocess
import sys
import threading
from dataclasses import replace

import numpy as np

from ..reconstruction.fast import FastSettings, reconstruct_fast_log
from ..reconstruction.reconstruct import log_sigma_table, log_table
from .background import background, background_process

__all__ = ["BACKGROUND_PREVIEW_SETTINGS", "PREVIEW_SETTINGS", "solve_in_background", "solve_preview"]

log = logging.getLogger(__name__)

#: The intermediate (preview) solve: the cold fast solve, cut short.  It keeps the coarse-grid fill of a blind
#: region (:func:`~gonio.reconstruction.fast.coarse_fill`): the final table's error estimate reads the change
#: from the last preview as a measure of how much a cell depends on the readings, which a fill the final
#: table has and the preview lacks would swamp out of reach (dark-red-paint: estimated 5.7 dB low).
PREVIEW_SETTINGS = FastSettings(iterations=12, weighted_iterations=None)
#: The previews made in the background while the run measures skip that fill: its band test and coarse solve
#: cost three to five times the preview, on the core the acquisition shares.  The last preview, made when the
#: run has ended, is a full one.
BACKGROUND_PREVIEW_SETTINGS = replace(PREVIEW_SETTINGS, coarse_factor=1)

_lock = threading.Lock()
_worker = None


def solve_preview(cells, values, settings=PREVIEW_SETTINGS, sigma=None):
    """``(log estimate (3, *GRID), eps)`` of a preview fast reconstruction from these readings.

    ``sigma`` ``(m, 3)``: standard deviations of ``values`` (0 or NaN:
    exact), weighed as :func:`~gonio.reconstruction.reconstruct.reconstruct`
    does; None or all exact: the unweighted solve.
    """
    measured, logs, eps = log_table(cells, values)
    if sigma is not None:
        sigma = np.asarray(sigma, dtype=float).reshape(np.shape(values))
        sigma = sigma if np.any(sigma > 0) else None
    log_sigma = log_sigma_table(cells, np.asarray(values, dtype=float), sigma, eps)
    return reconstruct_fast_log(measured, logs, settings=settings, sigma=log_sigma), eps


def _start():
    return subprocess.Popen([sys.executable, "-P", "-m", __name__], stdin=subprocess.PIPE, stdout=subprocess.PIPE)


def solve_in_background(cells, values, settings=PREVIEW_SETTINGS, sigma=None):
    """:func:`solve_preview` in the worker process (module docstring); the same result."""
    global _worker
    with _lock:
        try:
            if _worker is None or _worker.poll() is not None:
                _worker = _start()
            pickle.dump((cells, values, settings, sigma), _worker.stdin, protocol=pickle.HIGHEST_PROTOCOL)
            _worker.stdin.flush()
            ok, answer = pickle.load(_worker.stdout)
        except (OSError, EOFError, pickle.UnpicklingError) as error:
            log.warning("the preview worker process failed (%s); solving in this thread", error)
            if _worker is not None:
                _worker.kill()
                _worker.wait()
            _worker = None
            ok, answer = None, None
    if ok is None:
        with background():
            return solve_preview(cells, values, settings, sigma)
    if not ok:
        raise answer
    return answer


def main():
    """The worker's loop: a pickled ``(cells, values, settings, sigma)`` in, an ``(ok, answer)`` pair out.

    ``(True, result)`` or ``(False, error)``.
    """
    background_process()
    stdin, stdout = sys.stdin.buffer, sys.stdout.buffer
    while True:
        try:
            cells, values, settings, sigma = pickle.load(stdin)
        except EOFError:  # the service is gone
            return
        try:
            answer = (True, solve_preview(cells, values, settings, sigma))
        except Exception as error:  # sent back and raised there
            answer = (False, error)
        pickle.dump(answer, stdout, protocol=pickle.HIGHEST_PROTOCOL)
        stdout.flush()


if __name__ == "__main__":
    main()
