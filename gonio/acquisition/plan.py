"""Measurement plans: which cells a run measures, in which order, at which arm angles, and how long it takes.

:func:`make_plan` turns a sampling rate into a :class:`Plan`:

1. **cells** -- :func:`gonio.reconstruction.sampling.sample_cells` on the
   valid mask (:func:`gonio.reconstruction.geometry.geometric_valid_mask`):
   ``round(rate * valid)`` cells, drawn at random per block.  The ones the
   rig cannot reach at any half-vector azimuth
   (:meth:`gonio.devices.rig_model.RigModel.poses_for_cells`) are dropped and
   counted (``counts.unreachable``); the reconstruction fills them in with
   the cells nobody sampled.
2. **order** -- a greedy nearest-neighbour tour (:func:`order_cells`) in a
   space where distance follows the rig's move time, starting next to the
   home pose, then
3. **poses** -- :meth:`RigModel.poses_for_cells` with ``chain=True`` in that
   order: each cell's free half-vector azimuth is the one of the quickest
   move from the pose before it.
4. **time** -- the sum of the move times (:meth:`RigModel.move_times`) from
   the home pose (the rig's ``home_pose_deg``, where it parks after ``HOME``)
   through every entry, plus a fixed overhead per reading:
   ``exposure_ms + READOUT_MS`` (:data:`READOUT_MS`, the sensor's readout and
   the serial round trips of ``MEAS``).  Homing, calibration and retries are
   not included.
5. **saving** -- ``travel_saved`` compares the plan's move seconds with
   those of the same cells in a random order (drawn from the plan's seed),
   poses re-chosen along it by the same chained rule -- what the ordering
   alone saves (:func:`_random_order_seconds`; from a random stretch of
   8,192 entries for a longer plan, within 1-2 %).

Plan file (JSON, ``format`` ``"gonio-plan"``, ``version`` 1), written by
:meth:`Plan.save` and checked field by field by :meth:`Plan.load`::

    {
      "format": "gonio-plan",            # always this string
      "version": 1,                      # this module reads version 1 only
      "created": "2025-01-01T12:00:00+00:00",   # ISO 8601, informational
      "rate": 0.05, "seed": 0, "block": [10, 10, 10],   # how the cells were drawn
      "rig": {...},                      # RigModel.as_dict(): the rig the poses are for
      "exposure_ms": 10.0,               # exposure of every reading (> 0)
      "readout_ms": 50.0,                # overhead per reading besides the exposure (>= 0)
      "home_pose_deg": [0, 0, 0, 30],    # where the estimate starts
      "ordering": "nearest-neighbour",   # how the entries were ordered (informational)
      "counts": {"valid": ..., "sampled": ..., "planned": ..., "unreachable": ...},
      "estimated_seconds": ...,          # moves + readings of the plan as made
      "full_grid_seconds": ...,          # the same for every reachable valid cell, serpentine order
      "travel_saved": {"random_order_seconds": ..., "planned_seconds": ...,
                       "seconds": ..., "fraction": ...},   # moves only
      "note": "...",                     # optional, free text
      "entries": [
        {"entry": 0, "cell": 123456, "pose_deg": [LA, LE, SA, SE]},
        ...
      ]
    }

Entries are measured in the order of the list.  ``cell`` is a flat index (C
order over ``(90, 90, 180)``); ``pose_deg`` the four arm angles in degrees
(light azimuth, light elevation, sensor azimuth, sensor elevation), which
must be a pose the plan's rig accepts (:meth:`RigModel.check_pose`) and
measure that cell (:meth:`RigModel.cell_of_pose`).  ``entry`` is the
entry's **identity**, not its position: the sample store keys readings by
``(run, entry)`` and a resumed run skips the entries already measured, so
entry numbers must be unique integers >= 0 but need not be contiguous or
ascending.  :func:`make_plan` numbers them ``0..n-1`` in measurement order.
A person may edit a plan -- delete entries, reorder them, add entries with
new numbers (a cell may appear twice, to re-measure it) -- and it still
loads; never renumber the entries of a plan a run has started, or the run's
readings no longer match.  ``counts``, ``estimated_seconds`` and
``travel_saved`` describe the plan as :func:`make_plan` made it;
:meth:`Plan.estimate` recomputes the duration of the entries as they are.

Errors in a plan file raise :class:`PlanError` naming the file, the field
(``entries[12].pose_deg``) and what is accepted.

Ordering (measured on the reference rig, 5 %, seed 0: 43,864 reachable
entries; move time of the plan, settle included): grid C order 6.28 h,
serpentine over the grid indices 5.70 h, serpentine strips over the arm
elevations and azimuth difference 5.04 h, the nearest-neighbour tour
described in :func:`order_cells` 4.41 h (in 0.3 s; a random order, poses
re-chosen along it, 15.6 h).  Two refinements were measured and left out
for their cost: 2-opt on the tour (-1 %, +3 s) and a greedy step by the
exact move time of every phi_h candidate (-2 %, +4 s).
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from functools import lru_cache
from pathlib import Path

import numpy as np

from ..errors import GonioError
from ..files import read_text, write_atomic
from ..devices.rig_file import RigConfigError
from ..devices.rig_model import RigModel
from ..reconstruction.geometry import geometric_valid_mask
from ..reconstruction.grid import GRID_SHAPE, N_CELLS
from ..reconstruction.sampling import DEFAULT_BLOCK, sample_cells

__all__ = [
    "DEFAULT_EXPOSURE_MS",
    "FORMAT",
    "Plan",
    "PlanError",
    "READOUT_MS",
    "VERSION",
    "format_duration",
    "full_grid_seconds",
    "make_plan",
    "order_cells",
]

FORMAT = "gonio-plan"
VERSION = 1

#: Exposure of each reading (ms) unless a plan says otherwise.
DEFAULT_EXPOSURE_MS = 10.0

#: Milliseconds per reading besides the exposure: sensor readout plus the
#: serial round trips of ``MEAS`` and the status polls around it (the
#: reference rig's sensor reads out in about 30 ms; two 115200-baud round
#: trips and polling take about 20 ms more).
READOUT_MS = 50.0

#: Decimals of the angles written to a plan file: 1e-9 degrees, as many as
#: the wire protocol's 12 significant digits carry for angles of 100 degrees
#: and more (``gonio.devices.protocol.format_number``).
POSE_DECIMALS = 9

#: Neighbours each cell's tour step considers before falling back to a search
#: among all the cells not yet visited.
_NEIGHBOURS = 10

#: Entries of a random order chained to estimate its move time (a random
#: order's moves are alike, so a long random stretch gives the mean of all).
_RANDOM_SAMPLE = 8192

_TOP_KEYS = ("format", "version", "created", "rate", "seed", "block", "rig", "exposure_ms", "readout_ms",
             "home_pose_deg", "ordering", "counts", "estimated_seconds", "full_grid_seconds",
             "travel_saved", "note", "entries")
_OPTIONAL_KEYS = ("note",)
_COUNT_KEYS = ("valid", "sampled", "planned", "unreachable")
_TRAVEL_KEYS = ("random_order_seconds", "planned_seconds", "seconds", "fraction")
_ENTRY_KEYS = ("entry", "cell", "pose_deg")
_MAX_ENTRY = 2 ** 63 - 1  # SQLite INTEGER


class PlanError(GonioError, ValueError):
    """A plan file (or dict) that is not a valid plan.

    The message names the source (the file), the field (``entries[12].pose_deg``)
    and what is accepted; ``source`` and ``field`` hold the first two.
    """

    def __init__(self, source, field_name, message):
        self.source = str(source)
        self.field = field_name
        where = f"field '{field_name}'" if field_name else "file"
        super().__init__(f"plan {self.source}: {where}: {message}")


# --------------------------------------------------------------------------- helpers



def format_duration(seconds) -> str:
    """Seconds as a person reads a duration: ``"42 s"``, ``"12 min"``, ``"7 h 12 min"``, ``"3 d 4 h"``."""
    s = float(seconds)
    if not math.isfinite(s):
        return "unknown"
    if s < 60:
        return f"{s:.0f} s"
    minutes = int(round(s / 60))
    if minutes < 60:
        return f"{minutes} min"
    hours, minutes = divmod(minutes, 60)
    if hours < 48:
        return f"{hours} h {minutes} min"
    hours = int(round(s / 3600))
    days, hours = divmod(hours, 24)
    return f"{days} d {hours} h"


def _rig_dict(rig):
    """``rig.as_dict()`` with the degrees' float noise (59.99999999999999) rounded off where that gives the same rig.

    Without ``home``: a plan keeps the home pose in ``home_pose_deg`` (:meth:`Plan.rig_model` puts it back).
    """
    data = rig.as_dict()
    data.pop("home")

    def rounded(value):
        if isinstance(value, dict):
            return {k: rounded(v) for k, v in value.items()}
        if isinstance(value, float):
            return float(f"{value:.12g}")
        return value

    tidy = rounded(data)
    try:
        return tidy if RigModel.from_dict({**tidy, "home": list(rig.home_pose_deg)}) == rig else data
    except RigConfigError:  # pragma: no cover - rounding a valid rig keeps it valid
        return data


def _home_radians(home_pose_deg):
    return np.radians(np.asarray(home_pose_deg, dtype=float))


def _move_seconds(rig, poses, home):
    """Total move time from ``home`` through ``poses`` ``(n, 4)`` (radians), in order."""
    if len(poses) == 0:
        return 0.0
    path = np.vstack([home[None, :], poses])
    return float(rig.move_times(path[:-1], path[1:]).sum())


def _reading_seconds(exposure_ms, readout_ms):
    return (float(exposure_ms) + float(readout_ms)) / 1000.0


def _embedding(poses, rig):
    """Coordinates of poses ``(n, 4)`` (radians) in which distance follows move time on ``rig``.

    Rotating the sample by the free half-vector azimuth phi_h turns both
    azimuths together and leaves the elevations and the azimuth difference
    alone, so a cell is (its elevations, its azimuth difference, and where
    its azimuths sit on the ``azimuth_step`` lattice of phi_h).  Per
    coordinate, in azimuth degrees: each elevation times the azimuth axes'
    acceleration over its own (short moves take ``2 sqrt(d / accel)``; 1.5
    on the reference rig); the azimuth difference x 0.5 (re-choosing phi_h
    splits a change between the two arms); the mean azimuth modulo the
    ``azimuth_step`` lattice as a circle (phi_h can only cancel multiples of
    the step, the rest the arms must travel).  The weights of the last two
    were tuned on the reference rig (module docstring); any rig gets a valid
    plan.
    """
    deg = np.degrees(poses)
    la, le, sa, se = deg[:, 0], deg[:, 1], deg[:, 2], deg[:, 3]
    azimuth_accel = 0.5 * (rig.accels[0] + rig.accels[2])
    w_le, w_se = azimuth_accel / rig.accels[1], azimuth_accel / rig.accels[3]
    step = math.degrees(rig.azimuth_step)
    difference = np.mod(sa - la, 360.0)
    phase = np.mod(0.5 * (la + sa), step) / step * 2 * np.pi
    radius = 2.0 * step / (2 * np.pi)
    return np.stack([w_le * le, w_se * se, 0.5 * difference, radius * np.cos(phase), radius * np.sin(phase)],
                    axis=1)


def _greedy_tour(points, start, neighbours=_NEIGHBOURS):
    """Nearest-neighbour tour over ``points`` ``(n, d)`` from index ``start``: an order of ``0..n-1``.

    Each step goes to the nearest unvisited of the point's ``neighbours``
    nearest points (one KD-tree query for all points up front); when all of
    them are visited, to the nearest unvisited point found in a KD-tree of
    the unvisited points, rebuilt when half of it has been visited.
    """
    from scipy.spatial import cKDTree

    n = len(points)
    if n <= 2:
        return np.array([start] + [i for i in range(n) if i != start], dtype=np.intp)
    _, near = cKDTree(points).query(points, k=min(neighbours + 1, n))
    near = near.tolist()
    visited = bytearray(n)
    order = [0] * n
    sub = sub_index = None
    sub_size = 0
    current = start
    remaining = n
    for step in range(n):
        order[step] = current
        visited[current] = 1
        remaining -= 1
        if remaining == 0:
            break
        following = -1
        for candidate in near[current]:
            if not visited[candidate]:
                following = candidate
                break
        while following < 0:
            if sub is None or sub_size > 2 * remaining:
                sub_index = np.flatnonzero(np.frombuffer(bytes(visited), dtype=np.uint8) == 0)
                sub = cKDTree(points[sub_index])
                sub_size = sub_index.size
            k = 16
            while following < 0:
                _, found = sub.query(points[current], k=min(k, sub_size))
                for candidate in np.atleast_1d(sub_index[found]).tolist():
                    if not visited[candidate]:
                        following = candidate
                        break
                if following >= 0 or k >= sub_size or k >= 1024:
                    break
                k *= 4
            if following < 0:
                sub = None  # stale: rebuild from the unvisited points
        current = following
    return np.asarray(order, dtype=np.intp)


def order_cells(cells, rig, home_pose_deg=None, first_poses=None):
    """Order reachable cells to cut arm travel; returns ``(order, poses)``.

    ``order`` is a permutation of ``range(len(cells))``; ``poses`` ``(n, 4)``
    (radians) are the arm angles of ``cells[order]``, chosen along the tour
    by :meth:`RigModel.poses_for_cells` with ``chain=True`` from the home
    pose.  The tour: every cell's pose at its first reachable phi_h, mapped
    by :func:`_embedding` into a space where distance follows move time, and
    visited nearest-neighbour first (:func:`_greedy_tour`) from the cell
    nearest to the home pose.  About 2 s for 50,000 cells, most of it the
    pose chaining.  ``first_poses``: ``rig.poses_for_cells(cells)[0]`` if the
    caller has it.  Raises ValueError if a cell is unreachable.
    """
    cells = np.asarray(cells, dtype=np.intp).reshape(-1)
    home = _home_radians(rig.home_pose_deg if home_pose_deg is None else home_pose_deg)
    if cells.size == 0:
        return np.zeros(0, dtype=np.intp), np.zeros((0, 4))
    if first_poses is None:
        first, reachable = rig.poses_for_cells(cells)
    else:
        first = np.asarray(first_poses, dtype=float).reshape(cells.size, 4)
        reachable = np.isfinite(first).all(axis=1)
    if not reachable.all():
        raise ValueError(f"{int((~reachable).sum())} cells are unreachable on rig {rig.name!r}")
    points = _embedding(first, rig)
    start = int(np.argmin(np.sum((points - _embedding(home[None, :], rig)) ** 2, axis=1)))
    order = _greedy_tour(points, start)
    poses, reachable = rig.poses_for_cells(cells[order], previous=home, chain=True)
    if not reachable.all():  # pragma: no cover - the same rule as above
        raise ValueError("a cell became unreachable while chaining poses")
    return order, poses


@lru_cache(maxsize=4)
def _full_grid(rig, home_pose_deg):
    """``(reachable cells, move seconds)`` of measuring every reachable valid cell in serpentine order."""
    flat = np.flatnonzero(geometric_valid_mask().ravel())
    i, j, k = np.unravel_index(flat, GRID_SHAPE)
    # Serpentine: theta_d runs back and forth within theta_h, phi_d within each (theta_h, theta_d) row.
    k_sweep = np.where((i * GRID_SHAPE[1] + j) % 2 == 1, -k, k)
    j_sweep = np.where(i % 2 == 1, -j, j)
    flat = flat[np.lexsort((k_sweep, j_sweep, i))]
    poses, reachable = rig.poses_for_cells(flat)  # vectorised: the first reachable phi_h of each cell
    poses = poses[reachable]
    return int(reachable.sum()), _move_seconds(rig, poses, _home_radians(home_pose_deg))


def full_grid_seconds(rig=None, exposure_ms=DEFAULT_EXPOSURE_MS, readout_ms=READOUT_MS,
                      home_pose_deg=None):
    """Estimated seconds to measure every valid cell the rig can reach, for comparison with a plan.

    Serpentine order over the grid (``theta_h`` slowest, ``theta_d`` and
    ``phi_d`` sweeping back and forth), each cell at its first reachable
    phi_h (vectorised, about 1 s; cached per rig), moves from the home pose
    plus ``exposure_ms + readout_ms`` per reading.
    """
    rig = RigModel.default() if rig is None else rig
    home_pose_deg = rig.home_pose_deg if home_pose_deg is None else home_pose_deg
    n, moves = _full_grid(rig, tuple(float(a) for a in home_pose_deg))
    return moves + n * _reading_seconds(exposure_ms, readout_ms)


def _random_order_seconds(rig, cells, home, seed):
    """Estimated move seconds of the same cells in a random order, poses chained along it.

    Up to :data:`_RANDOM_SAMPLE` cells in a random order are chained exactly;
    for a longer plan the mean move of that stretch stands for every move
    (all moves of a random order are alike), so the estimate costs the same
    for any plan size.
    """
    n = len(cells)
    if n == 0:
        return 0.0
    rng = np.random.default_rng([int(seed), 0x5EED])
    sample = rng.permutation(n)[:_RANDOM_SAMPLE]
    poses, _ = rig.poses_for_cells(np.asarray(cells)[sample], previous=home, chain=True)
    path = np.vstack([home[None, :], poses])
    times = rig.move_times(path[:-1], path[1:])
    if len(sample) == n:
        return float(times.sum())
    return float(times[0] + times[1:].mean() * (n - 1))


def _pose_degrees(poses, rig):
    """Poses (radians) as the degrees written to a plan, each still a pose ``rig`` accepts.

    Rounded to :data:`POSE_DECIMALS`; an angle that the rounding (or the
    trip through degrees) moved past an axis limit is stepped back inside.
    """
    deg = np.round(np.degrees(poses), POSE_DECIMALS)
    for _ in range(64):
        rad = np.radians(deg)
        low = rad < rig.lower
        high = rad > rig.upper
        if not (low.any() or high.any()):
            break
        deg = np.where(low, np.nextafter(deg, np.inf), deg)
        deg = np.where(high, np.nextafter(deg, -np.inf), deg)
    return deg


def _bad_poses(rig, cells, poses_deg):
    """Bool mask of the entries whose pose (degrees) the rig refuses or that measure another cell."""
    if len(cells) == 0:
        return np.zeros(0, dtype=bool)
    rad = np.radians(poses_deg)
    bad = rig.check_poses(rad) != None  # noqa: E711 - object array of None / reason codes
    ok = ~bad
    bad[ok] = rig.cells_of_poses(rad[ok]) != np.asarray(cells)[ok]
    return bad


def _checked_degrees(rig, cells, poses):
    """The poses (radians) of ``cells`` as plan degrees the rig accepts; ``(degrees, kept)``.

    Rounded degrees first (:func:`_pose_degrees`); an entry the rounding
    spoilt keeps full precision; one whose chained pose the rig still refuses
    (an angle exactly on a limit, e.g. theta_d on ``min_arm_angle / 2``,
    that the phi_h rotation moved across it by a rounding error) takes the
    cell's first reachable phi_h instead, and if even that fails it is
    dropped (``kept`` False) and counted unreachable.
    """
    deg = _pose_degrees(poses, rig)
    bad = _bad_poses(rig, cells, deg)
    if bad.any():
        deg[bad] = np.degrees(poses[bad])
        bad[bad] = _bad_poses(rig, cells[bad], deg[bad])
    if bad.any():
        rows = np.flatnonzero(bad)
        alternative, reachable = rig.poses_for_cells(cells[rows])
        for row, pose, ok in zip(rows, alternative, reachable):
            if not ok:
                continue
            for candidate in (_pose_degrees(pose[None, :], rig)[0], np.degrees(pose)):
                if not _bad_poses(rig, cells[row:row + 1], candidate[None, :])[0]:
                    deg[row] = candidate
                    bad[row] = False
                    break
    return deg, ~bad


def _pose_problems(rig, cells, poses_deg):
    """Index and message of the first entry whose pose the rig refuses or that measures another cell."""
    if len(cells) == 0:
        return None
    rad = np.radians(poses_deg)
    reasons = rig.check_poses(rad)
    refused = np.flatnonzero(reasons != None)  # noqa: E711 - object array of None / reason codes
    if refused.size:
        i = int(refused[0])
        why = {"RANGE": "an axis outside its travel limits",
               "BLOCKED": "light and sensor closer than the rig's min_arm_angle"}.get(reasons[i], reasons[i])
        return i, f"the plan's rig refuses this pose ({reasons[i]}: {why}); accepted: a pose within the rig's limits"
    measured = rig.cells_of_poses(rad)
    wrong = np.flatnonzero(measured != cells)
    if wrong.size:
        i = int(wrong[0])
        return i, (f"measures cell {int(measured[i])}, not the entry's cell {int(cells[i])}; accepted: the "
                   f"arm angles of that cell (RigModel.pose_for_cell), or change the cell")
    return None


# --------------------------------------------------------------------------- the plan


@dataclass(eq=False)
class Plan:
    """A measurement plan: entries (identity, cell, pose) in measurement order, with how they were made.

    ``entry_ids``, ``cells`` (int64 ``(n,)``) and ``poses_deg`` (float
    ``(n, 4)``, degrees) are parallel arrays in measurement order; the other
    fields are those of the plan file (module docstring).  Make one with
    :func:`make_plan`, read one with :meth:`load` or :meth:`from_dict`.
    """

    rate: float
    seed: int
    block: tuple
    rig: dict
    exposure_ms: float
    readout_ms: float
    counts: dict
    estimated_seconds: float
    full_grid_seconds: float
    travel_saved: dict
    entry_ids: np.ndarray
    cells: np.ndarray
    poses_deg: np.ndarray
    created: str = ""
    ordering: str = "nearest-neighbour"
    home_pose_deg: tuple = field(default_factory=lambda: RigModel.default().home_pose_deg)
    note: str | None = None
    source: str = field(default="<plan>", repr=False)

    def __len__(self):
        return int(self.cells.size)

    # -- views --------------------------------------------------------------

    @property
    def entries(self):
        """The entries as the file lists them: ``[{"entry", "cell", "pose_deg"}, ...]``."""
        return [{"entry": int(e), "cell": int(c), "pose_deg": [float(a) for a in p]}
                for e, c, p in zip(self.entry_ids, self.cells, self.poses_deg)]

    def entry_cells(self):
        """``{entry number: cell}`` of every entry."""
        return dict(zip(self.entry_ids.tolist(), self.cells.tolist()))

    def poses(self):
        """Arm angles of the entries in radians, ``(n, 4)`` (what ``Pose(*row)`` takes)."""
        return np.radians(self.poses_deg)

    def rig_model(self) -> RigModel:
        """The plan's rig as a :class:`RigModel` (validated), its home pose the plan's ``home_pose_deg``.

        The plan's home pose is taken as the file gives it (not checked against the rig's limits, as it
        never was), so every plan that loads keeps its rig.
        """
        rig = RigModel.from_dict(self.rig, source=f"{self.source} rig")
        return replace(rig, home_pose_deg=tuple(float(a) for a in self.home_pose_deg))

    def reading_seconds(self):
        """Seconds per reading besides the move: ``(exposure_ms + readout_ms) / 1000``."""
        return _reading_seconds(self.exposure_ms, self.readout_ms)

    def estimate(self, skip=()):
        """Duration of the entries as they are now (e.g. after an edit), skipping entry numbers ``skip``.

        Returns ``{"entries", "move_seconds", "reading_seconds", "total_seconds"}``:
        moves from the home pose through the remaining entries in order plus
        the overhead per reading.  A resumed run passes the entries already
        measured (its remaining time is then counted from the home pose).
        """
        keep = ~np.isin(self.entry_ids, np.fromiter(skip, dtype=np.int64)) if skip else slice(None)
        poses = self.poses()[keep]
        moves = _move_seconds(self.rig_model(), poses, _home_radians(self.home_pose_deg))
        readings = len(poses) * self.reading_seconds()
        return {"entries": len(poses), "move_seconds": moves, "reading_seconds": readings,
                "total_seconds": moves + readings}

    def summary(self):
        """Everything but the entries (what ``gonio plan --json`` prints)."""
        data = self.to_dict()
        data.pop("entries")
        data["entries"] = len(self)
        return data

    # -- serialisation ------------------------------------------------------

    def to_dict(self):
        """The plan file's structure (module docstring), JSON-ready."""
        data = {
            "format": FORMAT,
            "version": VERSION,
            "created": self.created,
            "rate": float(self.rate),
            "seed": int(self.seed),
            "block": [int(b) for b in self.block],
            "rig": self.rig,
            "exposure_ms": float(self.exposure_ms),
            "readout_ms": float(self.readout_ms),
            "home_pose_deg": [float(a) for a in self.home_pose_deg],
            "ordering": self.ordering,
            "counts": {k: int(self.counts[k]) for k in _COUNT_KEYS},
            "estimated_seconds": float(self.estimated_seconds),
            "full_grid_seconds": float(self.full_grid_seconds),
            "travel_saved": {k: float(self.travel_saved[k]) for k in _TRAVEL_KEYS},
        }
        if self.note is not None:
            data["note"] = self.note
        data["entries"] = self.entries
        return data

    def to_json(self) -> str:
        """The plan file's text: the header indented, one entry per line (easy to read, diff and edit)."""
        head = self.to_dict()
        head["entries"] = "@ENTRIES@"
        text = json.dumps(head, indent=2, allow_nan=False)
        # Short lists of numbers ("block", "home_pose_deg") on one line.
        text = re.sub(r"\[\s+([-0-9.e+,\s]*?)\s+\]", lambda m: "[" + re.sub(r",\s+", ", ", m.group(1)) + "]", text)
        lines = [f'    {{"entry": {int(e)}, "cell": {int(c)}, "pose_deg": [{", ".join(repr(float(a)) for a in p)}]}}'
                 for e, c, p in zip(self.entry_ids, self.cells, self.poses_deg)]
        body = "[\n" + ",\n".join(lines) + "\n  ]" if lines else "[]"
        return text.replace('"@ENTRIES@"', body) + "\n"

    def save(self, path):
        """Write the plan file to ``path`` atomically (a reader never sees half a plan)."""
        write_atomic(path, self.to_json())
        self.source = str(path)

    @classmethod
    def load(cls, path):
        """Read and validate a plan file; :class:`PlanError` naming the file and the field if it is not one."""
        path = Path(path)
        text = read_text(path, lambda message: PlanError(path, None, message))
        return cls.from_json(text, source=str(path))

    @classmethod
    def from_json(cls, text, source="<plan>"):
        """A plan from the file's text (validated, see :meth:`from_dict`)."""
        def refuse(constant):
            raise ValueError(f"{constant} is not JSON")
        try:
            data = json.loads(text, parse_constant=refuse)
        except json.JSONDecodeError as error:
            raise PlanError(source, None, f"not valid JSON (line {error.lineno} column {error.colno}: "
                                          f"{error.msg}); a truncated or hand-broken file?") from None
        except ValueError as error:
            raise PlanError(source, None, f"not valid JSON ({error})") from None
        return cls.from_dict(data, source=source)

    @classmethod
    def from_dict(cls, data, source="<dict>"):
        """A plan from the file's structure, every field checked.

        Raises :class:`PlanError` for: not an object; a missing or unknown
        field; ``format`` not ``"gonio-plan"``; a ``version`` other than 1;
        a field of the wrong type or out of range (``rate`` in (0, 1],
        ``seed`` an integer >= 0, ``block`` three integers >= 1, times and
        counts >= 0, ``exposure_ms`` > 0); a ``rig`` that is not a valid rig
        (:meth:`RigModel.from_dict`); counts that do not add up
        (``planned + unreachable == sampled <= valid``); an entry that is
        not ``{"entry", "cell", "pose_deg"}`` with an integer ``entry`` >= 0
        unique in the plan, an integer ``cell`` in ``0..1457999`` and four
        finite angles; a pose the rig refuses or that measures another cell.
        """
        v = _Validator(source)
        if not isinstance(data, dict):
            raise PlanError(source, None, f"expected a JSON object with fields {', '.join(_TOP_KEYS)}, "
                                          f"got {type(data).__name__}")
        # Format and version first: a newer plan's new fields are reported as a newer version.
        if "format" not in data or data["format"] != FORMAT:
            raise PlanError(source, "format", f"expected {FORMAT!r}, got {data.get('format', 'nothing')!r}; "
                                              "not a gonio plan")
        if "version" not in data:
            raise PlanError(source, "version", f"missing; expected the integer {VERSION}")
        version = v.integer(data["version"], "version", f"the integer {VERSION}")
        if version != VERSION:
            newer = " (written by a newer gonio)" if version > VERSION else ""
            raise PlanError(source, "version", f"version {version}{newer} is not supported; this gonio reads "
                                               f"version {VERSION}")
        for key in data:
            if key not in _TOP_KEYS:
                raise PlanError(source, key, f"unknown field; accepted: {', '.join(_TOP_KEYS)}")
        for key in _TOP_KEYS:
            if key not in data and key not in _OPTIONAL_KEYS:
                raise PlanError(source, key, "missing")
        created = v.string(data["created"], "created", "an ISO 8601 date and time as text")
        rate = v.number(data["rate"], "rate", "a fraction in (0, 1]")
        if not 0 < rate <= 1:
            raise PlanError(source, "rate", f"expected a fraction in (0, 1], got {rate!r}")
        seed = v.integer(data["seed"], "seed", "an integer >= 0", minimum=0)
        block = data["block"]
        if not isinstance(block, list) or len(block) != 3:
            raise PlanError(source, "block", f"expected a list of three integers >= 1, got {block!r}")
        block = tuple(v.integer(b, f"block[{i}]", "an integer >= 1", minimum=1) for i, b in enumerate(block))
        if not isinstance(data["rig"], dict):
            raise PlanError(source, "rig", f"expected a rig table (RigModel.as_dict()), got "
                                           f"{type(data['rig']).__name__}")
        try:
            rig = RigModel.from_dict(data["rig"], source=f"{source} rig")
        except RigConfigError as error:
            key = f"rig.{error.key}" if error.key else "rig"
            where = f"key '{error.key}'" if error.key else "file"
            message = str(error).removeprefix(f"rig geometry {error.source}: {where}: ")
            raise PlanError(source, key, message) from None
        exposure = v.number(data["exposure_ms"], "exposure_ms", "a number of milliseconds > 0")
        if exposure <= 0:
            raise PlanError(source, "exposure_ms", f"expected a number of milliseconds > 0, got {exposure!r}")
        readout = v.number(data["readout_ms"], "readout_ms", "a number of milliseconds >= 0", minimum=0)
        home = data["home_pose_deg"]
        if not isinstance(home, list) or len(home) != 4:
            raise PlanError(source, "home_pose_deg", f"expected four angles in degrees [LA, LE, SA, SE], got {home!r}")
        home = tuple(v.number(a, f"home_pose_deg[{i}]", "a number of degrees") for i, a in enumerate(home))
        ordering = v.string(data["ordering"], "ordering", "text naming the ordering")
        note = data.get("note")
        if note is not None:
            note = v.string(note, "note", "text")
        counts = v.table(data["counts"], "counts", _COUNT_KEYS)
        counts = {k: v.integer(counts[k], f"counts.{k}", "an integer >= 0", minimum=0) for k in _COUNT_KEYS}
        if counts["planned"] + counts["unreachable"] != counts["sampled"] or counts["sampled"] > counts["valid"]:
            raise PlanError(source, "counts", f"expected planned + unreachable == sampled <= valid, got {counts}")
        estimated = v.number(data["estimated_seconds"], "estimated_seconds", "a number of seconds >= 0", minimum=0)
        full = v.number(data["full_grid_seconds"], "full_grid_seconds", "a number of seconds >= 0", minimum=0)
        travel = v.table(data["travel_saved"], "travel_saved", _TRAVEL_KEYS)
        travel = {k: v.number(travel[k], f"travel_saved.{k}", "a number") for k in _TRAVEL_KEYS}
        entry_ids, cells, poses = v.entries(data["entries"])
        problem = _pose_problems(rig, cells, poses)
        if problem is not None:
            i, message = problem
            raise PlanError(source, f"entries[{i}].pose_deg", f"{[float(a) for a in poses[i]]} {message}")
        return cls(rate=rate, seed=seed, block=block, rig=data["rig"], exposure_ms=exposure, readout_ms=readout,
                   counts=counts, estimated_seconds=estimated, full_grid_seconds=full, travel_saved=travel,
                   entry_ids=entry_ids, cells=cells, poses_deg=poses, created=created, ordering=ordering,
                   home_pose_deg=home, note=note, source=str(source))


class _Validator:
    """Type checks of plan fields, each raising :class:`PlanError` naming the field."""

    def __init__(self, source):
        self.source = source

    def fail(self, name, accepted, value):
        shown = repr(value)
        if len(shown) > 60:
            shown = shown[:57] + "..."
        raise PlanError(self.source, name, f"expected {accepted}, got {type(value).__name__} {shown}")

    def integer(self, value, name, accepted, minimum=None, maximum=None):
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(name, accepted, value)
        if (minimum is not None and value < minimum) or (maximum is not None and value > maximum):
            self.fail(name, accepted, value)
        return value

    def number(self, value, name, accepted, minimum=None):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(name, accepted, value)
        value = float(value)
        if not math.isfinite(value) or (minimum is not None and value < minimum):
            self.fail(name, accepted, value)
        return value

    def string(self, value, name, accepted):
        if not isinstance(value, str):
            self.fail(name, accepted, value)
        return value

    def table(self, value, name, keys):
        if not isinstance(value, dict):
            self.fail(name, f"an object with fields {', '.join(keys)}", value)
        for key in keys:
            if key not in value:
                raise PlanError(self.source, f"{name}.{key}", "missing")
        for key in value:
            if key not in keys:
                raise PlanError(self.source, f"{name}.{key}", f"unknown field; accepted: {', '.join(keys)}")
        return value

    def entries(self, value):
        if not isinstance(value, list):
            self.fail("entries", "a list of {\"entry\", \"cell\", \"pose_deg\"} objects", value)
        n = len(value)
        entry_ids = np.empty(n, dtype=np.int64)
        cells = np.empty(n, dtype=np.int64)
        poses = np.empty((n, 4), dtype=float)
        seen = {}
        for i, item in enumerate(value):
            where = f"entries[{i}]"
            if not isinstance(item, dict) or item.keys() != set(_ENTRY_KEYS):
                if isinstance(item, dict):
                    for key in _ENTRY_KEYS:
                        if key not in item:
                            raise PlanError(self.source, f"{where}.{key}", "missing")
                    extra = next(k for k in item if k not in _ENTRY_KEYS)
                    raise PlanError(self.source, f"{where}.{extra}",
                                    f"unknown field; accepted: {', '.join(_ENTRY_KEYS)}")
                self.fail(where, "an object {\"entry\": N, \"cell\": C, \"pose_deg\": [LA, LE, SA, SE]}", item)
            number = self.integer(item["entry"], f"{where}.entry", "an integer >= 0 (the entry's identity)",
                                  minimum=0, maximum=_MAX_ENTRY)
            if number in seen:
                raise PlanError(self.source, f"{where}.entry",
                                f"entry number {number} is also entries[{seen[number]}]; accepted: a number "
                                f"unique in the plan (not necessarily contiguous)")
            seen[number] = i
            entry_ids[i] = number
            cells[i] = self.integer(item["cell"], f"{where}.cell", f"an integer cell index in 0..{N_CELLS - 1}",
                                    minimum=0, maximum=N_CELLS - 1)
            pose = item["pose_deg"]
            if not isinstance(pose, list) or len(pose) != 4:
                self.fail(f"{where}.pose_deg", "a list of four angles in degrees [LA, LE, SA, SE]", pose)
            for a, angle in enumerate(pose):
                poses[i, a] = self.number(angle, f"{where}.pose_deg[{a}]", "a finite number of degrees")
        return entry_ids, cells, poses


# --------------------------------------------------------------------------- making a plan


def make_plan(rate, seed=0, block=DEFAULT_BLOCK, rig=None, exposure_ms=DEFAULT_EXPOSURE_MS,
              readout_ms=READOUT_MS, note=None) -> Plan:
    """Plan a run measuring ``round(rate * valid cells)`` cells (module docstring for the steps).

    Parameters
    ----------
    rate : float in (0, 1]
    seed : int >= 0
        Seed of the draw of the cells (and of the random order the saving
        is measured against).
    block : three ints
        Block shape of the per-block draw.
    rig : RigModel, optional
        Default: the reference rig (:meth:`RigModel.default`).
    exposure_ms, readout_ms : float
        Time per reading for the estimate (exposure > 0, readout >= 0).

    Raises ValueError for a bad rate, seed, block or exposure, or when no
    sampled cell is reachable.  About 2.5 s for the ~55,000 cells of a 5 %
    plan on an idle 2-core machine, plus about 2 s once per process (the
    valid mask, and the full-grid estimate per rig, are cached).
    """
    rig = RigModel.default() if rig is None else rig
    rate = float(rate)
    if not (math.isfinite(rate) and 0 < rate <= 1):
        raise ValueError(f"rate {rate!r} is outside (0, 1]; give a fraction, e.g. 0.05 for 5 %")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed {seed!r} is not an integer >= 0")
    block = tuple(int(b) for b in block)
    if len(block) != 3 or min(block) < 1:
        raise ValueError(f"block {block} is not three integers >= 1")
    exposure_ms, readout_ms = float(exposure_ms), float(readout_ms)
    if not (math.isfinite(exposure_ms) and exposure_ms > 0):
        raise ValueError(f"exposure {exposure_ms!r} ms is not a number > 0")
    if not (math.isfinite(readout_ms) and readout_ms >= 0):
        raise ValueError(f"readout {readout_ms!r} ms is not a number >= 0")
    home = _home_radians(rig.home_pose_deg)
    valid = geometric_valid_mask()
    sampled = sample_cells(valid, rate, seed=int(seed), block=block)
    first, reachable = rig.poses_for_cells(sampled)
    cells = sampled[reachable]
    if cells.size == 0:
        raise ValueError(f"rate {rate:g} samples {sampled.size} cells and the rig {rig.name!r} reaches none of "
                         "them; give a higher rate")
    order, poses = order_cells(cells, rig, first_poses=first[reachable])
    cells = cells[order]
    poses_deg, kept = _checked_degrees(rig, cells, poses)
    cells, poses_deg = cells[kept], poses_deg[kept]
    planned_moves = _move_seconds(rig, np.radians(poses_deg), home)
    random_moves = _random_order_seconds(rig, cells, home, seed)
    per_reading = _reading_seconds(exposure_ms, readout_ms)
    saved = random_moves - planned_moves
    return Plan(
        rate=rate, seed=int(seed), block=block, rig=_rig_dict(rig), exposure_ms=exposure_ms, readout_ms=readout_ms,
        counts={"valid": int(valid.sum()), "sampled": int(sampled.size), "planned": int(cells.size),
                "unreachable": int(sampled.size - cells.size)},
        estimated_seconds=planned_moves + cells.size * per_reading,
        full_grid_seconds=full_grid_seconds(rig, exposure_ms, readout_ms),
        travel_saved={"random_order_seconds": random_moves, "planned_seconds": planned_moves,
                      "seconds": saved, "fraction": saved / random_moves if random_moves > 0 else 0.0},
        entry_ids=np.arange(cells.size, dtype=np.int64), cells=cells.astype(np.int64), poses_deg=poses_deg,
        created=datetime.now(timezone.utc).isoformat(timespec="seconds"), ordering="nearest-neighbour",
        home_pose_deg=rig.home_pose_deg, note=note, source="<new plan>")
