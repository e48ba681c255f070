"""The demand forecast of the automatic exposure policy: what the entries left of a session will ask of its budget.

:class:`~gonio.acquisition.exposure.ExposurePolicy` sets the scale of its
allocation so that the entries left spend what remains of the budget; this
module predicts what they will take from their cells and the readings so
far::

    forecast = DemandForecast(cells)          # the flat grid cells of the entries left, in tour order or not
    forecast.demand_left()                    # None before the first entry is kept
    forecast.kept(cell, demand)               # an entry was kept, with what it took at scale 1
"""

from __future__ import annotations

__all__ = ["DemandForecast", "FORECAST_BIN"]

#: Bins of the demand forecast: a cell's theta_h and theta_d grid indices over this (a 9 x 9 grid).
FORECAST_BIN = 10


class DemandForecast:
    """What the entries left of a session will ask of the budget, from their cells and what was measured so far.

    The allocation's scale needs the demand of the entries *left*, but a
    tour visits the table region by region (often the bright ones first),
    so the entries measured so far predict the rest badly.  Here each entry
    left has a geometric weight ``g = cos(theta_i) ** -power``,
    known from its cell in advance, and a bin of (theta_h, theta_d)
    (:data:`FORECAST_BIN` grid steps square); a bin's demand per unit of
    ``g`` is learned from the entries kept in it, and a bin nobody has
    measured yet takes the mean over all of them.  Every update and
    :meth:`demand_left` are a few float operations.  ``power`` is the
    allocation's (:data:`~gonio.acquisition.exposure.ALLOCATION_POWER`).
    """

    def __init__(self, cells, power):
        import numpy as np

        from ..reconstruction.geometry import incoming_cosine
        from ..reconstruction.grid import GRID_SHAPE

        cells = np.asarray(cells, dtype=np.int64).reshape(-1)
        cos = np.clip(incoming_cosine(cells), 1e-3, 1.0) if cells.size else np.zeros(0)
        weights = cos ** -power
        theta_h, theta_d, _ = np.unravel_index(cells, GRID_SHAPE)
        bins = (theta_h // FORECAST_BIN) * (GRID_SHAPE[1] // FORECAST_BIN + 1) + theta_d // FORECAST_BIN
        self.entry = dict(zip(cells.tolist(), zip(bins.tolist(), weights.tolist())))
        size = int(bins.max()) + 1 if cells.size else 1
        self.left = np.bincount(bins, weights=weights, minlength=size).tolist()  # sum of g left per bin
        self.ratio_sum = [0.0] * size
        self.count = [0] * size
        self.seen_sum = 0.0  # what the seen bins' entries left will take
        self.unseen = float(sum(self.left))  # sum of g left in bins never measured
        self.total_ratio = 0.0
        self.total_count = 0

    def _rate(self, b):
        return self.ratio_sum[b] / self.count[b]

    def demand_left(self):
        """Expected demand of the entries left (at scale 1), or None before the first entry is kept."""
        if not self.total_count:
            return None
        return max(self.seen_sum + self.unseen * self.total_ratio / self.total_count, 0.0)

    def kept(self, cell, demand):
        """The entry of ``cell`` was kept with ``demand``: it leaves, and its bin learns from it."""
        found = self.entry.get(cell)
        if found is None:
            return
        b, weight = found
        if self.count[b]:
            self.seen_sum -= self.left[b] * self._rate(b)
        else:
            self.unseen -= self.left[b]
        self.left[b] = max(self.left[b] - weight, 0.0)
        ratio = demand / weight
        self.ratio_sum[b] += ratio
        self.count[b] += 1
        self.seen_sum += self.left[b] * self._rate(b)
        self.total_ratio += ratio
        self.total_count += 1
