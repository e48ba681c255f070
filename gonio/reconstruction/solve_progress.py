"""One fraction for the progress of a ``fast`` solve over its stages: the band test, the coarse fill, the fine solve.

Where the readings leave a blind region (a rig's reach), ``fast`` first
tests and makes a fill of it on coarser grids (:mod:`.fast`), which takes
about as long as the fine solve after it.  A progress bar fed by the fine
iterations alone would sit at 0 through all of that, so
:class:`SolveProgress` counts every stage in fine iterations (an iteration
on a grid ``f`` times coarser per axis costs about ``1 / f**3`` of one) and
reports the share done of all of them; a stage that turns out not to be
needed counts as done::

    stages = SolveProgress(progress, settings, weighted=True)
    fill = decide_coarse_fill(measured, logs, distance, settings, stages)     # reports the test
    reconstruct_fast_log(measured, logs, settings=settings, fill=fill, stages=stages)  # the fill, the solve
"""

from __future__ import annotations

import numpy as np

__all__ = ["SolveProgress", "is_weighted"]


def is_weighted(sigma, noise=0.0):
    """Whether ``fast``'s solve weighs its readings (so runs its weighted iterations): a log sd table with a
    positive entry, or a declared noise with one."""
    return sigma is not None and (noise > 0 or bool(np.any(np.asarray(sigma) > 0)))


class SolveProgress:
    """The stages ``"test"``, ``"fill"`` and ``"fine"`` of one solve with ``settings``, reported to ``callback``
    as one fraction in [0, 1] that never goes back (``callback`` None: nothing is reported)."""

    def __init__(self, callback, settings, weighted):
        self.callback = callback
        test = settings.coarse_test_short + settings.coarse_iterations
        self.units = {"test": test / settings.coarse_test_factor ** 3,
                      "fill": settings.coarse_iterations / settings.coarse_factor ** 3,
                      "fine": float(settings.solve_iterations(weighted))}
        self.done = dict.fromkeys(self.units, 0.0)
        self.total = sum(self.units.values())

    def reporter(self, stage, step=1, offset=0):
        """A callable taking the iterations done in ``stage`` on a grid ``step`` times coarser, after ``offset``
        fine-iteration units of it (None without a callback)."""
        if self.callback is None:
            return None
        per = 1.0 / step ** 3
        return lambda n: self._set(stage, offset + n * per)

    def skip(self, stage):
        """``stage`` is not needed (or was made before): it counts as done."""
        self._set(stage, self.units[stage])

    def _set(self, stage, units):
        self.done[stage] = min(max(units, self.done[stage]), self.units[stage])
        if self.callback is not None:
            self.callback(min(sum(self.done.values()) / self.total, 1.0))
