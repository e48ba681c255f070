"""Time estimates: the plan's duration, the full-grid comparison, move times and durations as text."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from gonio.acquisition.estimate import (
    DEFAULT_EXPOSURE_MS,
    READOUT_MS,
    format_duration,
    full_grid_seconds,
    home_radians,
    move_seconds,
    seconds_per_reading,
)
from gonio.devices.base import Pose


def test_time_estimate(reference_plan, reference_rig):
    plan, rig = reference_plan, reference_rig
    per_reading = (DEFAULT_EXPOSURE_MS + READOUT_MS) / 1000
    fixed_seconds = plan.travel_saved["planned_seconds"] + len(plan) * per_reading
    # auto exposure (the default): the budget per entry, at most 1.15x the same plan at a fixed 10 ms
    assert plan.auto_exposure
    assert plan.estimated_seconds == pytest.approx(plan.travel_saved["planned_seconds"]
                                                   + len(plan) * plan.exposure_budget_ms / 1000)
    assert fixed_seconds * 1.149 < plan.estimated_seconds <= fixed_seconds * 1.15
    assert plan.estimate()["total_seconds"] == pytest.approx(plan.estimated_seconds)
    fixed = replace(plan, exposure=None, exposure_budget_ms=None)
    assert fixed.estimate()["total_seconds"] == pytest.approx(fixed_seconds)
    poses = np.vstack([np.radians(rig.home_pose_deg), plan.poses()])
    moves = sum(rig.move_time(Pose(*a), Pose(*b)) for a, b in zip(poses[:-1], poses[1:]))
    assert plan.travel_saved["planned_seconds"] == pytest.approx(moves)
    # Every reachable valid cell: about the planned fraction of the sampled ones.
    reachable = plan.counts["valid"] * plan.counts["planned"] / plan.counts["sampled"]
    assert plan.full_grid_seconds > 0.97 * reachable * (rig.settle_time + per_reading)
    assert plan.full_grid_seconds == pytest.approx(full_grid_seconds(rig))
    assert plan.full_grid_seconds > 50 * plan.estimated_seconds  # 1 % of the cells


def test_move_seconds_and_seconds_per_reading(reference_plan, reference_rig):
    plan, rig = reference_plan, reference_rig
    home = home_radians(rig.home_pose_deg)
    assert np.array_equal(home, np.radians(rig.home_pose_deg))
    assert move_seconds(rig, np.zeros((0, 4)), home) == 0.0
    poses = plan.poses()[:50]
    path = np.vstack([home, poses])
    expected = sum(rig.move_time(Pose(*a), Pose(*b)) for a, b in zip(path[:-1], path[1:]))
    assert move_seconds(rig, poses, home) == pytest.approx(expected)
    assert seconds_per_reading(DEFAULT_EXPOSURE_MS, READOUT_MS) == pytest.approx(0.06)
    assert plan.reading_seconds() == plan.exposure_budget_ms / 1000  # auto: the budget per entry
    fixed = replace(plan, exposure=None, exposure_budget_ms=None)
    assert fixed.reading_seconds() == seconds_per_reading(plan.exposure_ms, plan.readout_ms)


def test_format_duration():
    assert format_duration(42) == "42 s"
    assert format_duration(12 * 60) == "12 min"
    assert format_duration(7 * 3600 + 12 * 60) == "7 h 12 min"
    assert format_duration(86 * 3600) == "3 d 14 h"
    assert format_duration(float("inf")) == "unknown"
