"""The travel ordering: a permutation whose chained poses measure the cells, and what it saves."""

from __future__ import annotations

import numpy as np
import pytest

from gonio.acquisition.tour import order_cells


def chained_moves(rig, cells):
    """Move seconds of measuring ``cells`` in the given order, poses chained from the home pose."""
    home = np.radians(rig.home_pose_deg)
    poses, reachable = rig.poses_for_cells(cells, previous=home, chain=True)
    assert reachable.all()
    path = np.vstack([home, poses])
    return float(rig.move_times(path[:-1], path[1:]).sum())


def test_ordering_beats_random_and_grid_order(reference_plan, reference_rig):
    plan, rig = reference_plan, reference_rig
    t = plan.travel_saved
    assert t["seconds"] > 0 and t["fraction"] > 0.3
    assert t["seconds"] == pytest.approx(t["random_order_seconds"] - t["planned_seconds"])
    assert t["planned_seconds"] == pytest.approx(plan.estimate()["move_seconds"])
    # The random-order figure is an estimate from a random stretch: check it against a whole random order.
    rng = np.random.default_rng(0)
    exact_random = chained_moves(rig, rng.permutation(plan.cells))
    assert t["random_order_seconds"] == pytest.approx(exact_random, rel=0.05)
    # And the tour beats measuring the same cells in grid order.
    assert t["planned_seconds"] < 0.9 * chained_moves(rig, np.sort(plan.cells))


def test_order_cells_is_a_permutation_with_chained_poses(reference_rig):
    rig = reference_rig
    cells = np.flatnonzero(rig.reachable_mask().ravel())[::997]
    order, poses = order_cells(cells, rig)
    assert np.array_equal(np.sort(order), np.arange(cells.size))
    assert np.array_equal(rig.cells_of_poses(poses), cells[order])
    assert all(reason is None for reason in rig.check_poses(poses))
    # The poses are those chained along the tour from the home pose.
    chained, _ = rig.poses_for_cells(cells[order], previous=np.radians(rig.home_pose_deg), chain=True)
    assert np.array_equal(poses, chained)
    assert chained_moves(rig, cells[order]) < 0.9 * chained_moves(rig, cells)


def test_order_cells_refuses_unreachable_cells(reference_rig):
    rig = reference_rig
    unreachable = np.flatnonzero(~rig.reachable_mask().ravel())[:3]
    reachable = np.flatnonzero(rig.reachable_mask().ravel())[:3]
    with pytest.raises(ValueError, match="3 cells are unreachable"):
        order_cells(np.concatenate([reachable, unreachable]), rig)
    order, poses = order_cells([], rig)
    assert order.shape == (0,) and poses.shape == (0, 4)
