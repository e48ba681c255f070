"""The order a plan measures its cells in: a tour that cuts arm travel, and what it saves.

:func:`order_cells` orders reachable cells by a greedy nearest-neighbour tour
(:func:`_greedy_tour`) in a space where distance follows the rig's move
time (:func:`_embedding`), starting next to the home pose, and chooses each
cell's free half-vector azimuth along it: the one of the quickest move from
the pose before (:meth:`gonio.devices.rig_model.RigModel.poses_for_cells`
with ``chain=True``).  :func:`random_order_seconds` estimates the move time
of the same cells in a random order, poses chained by the same rule: what a
plan's ``travel_saved`` measures the ordering against.  The orderings
compared when this one was chosen are in ``docs/plan_ordering.md``.

Examples
--------
>>> from gonio.devices.rig_model import RigModel
>>> rig = RigModel.default()
>>> cells = np.flatnonzero(rig.reachable_mask().ravel())[::1000]
>>> order, poses = order_cells(cells, rig)       # measure cells[order], at poses (radians)
>>> sorted(order.tolist()) == list(range(len(cells))), poses.shape == (len(cells), 4)
(True, True)
"""

from __future__ import annotations

import math

import numpy as np

from .estimate import home_radians

__all__ = ["order_cells", "random_order_seconds"]

#: Neighbours each cell's tour step considers before falling back to a search
#: among all the cells not yet visited.
_NEIGHBOURS = 10

#: Entries of a random order chained to estimate its move time (a random
#: order's moves are alike, so a long random stretch gives the mean of all).
_RANDOM_SAMPLE = 8192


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
    were tuned on the reference rig (``docs/plan_ordering.md``); any rig
    gets a valid plan.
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
    home = home_radians(rig.home_pose_deg if home_pose_deg is None else home_pose_deg)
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


def random_order_seconds(rig, cells, home, seed):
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
