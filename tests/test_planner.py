"""Making a plan: exact counts, poses the rig accepts for their cells, refused arguments, another rig."""

from __future__ import annotations

import numpy as np
import pytest

from gonio.acquisition import planner
from gonio.acquisition.plan import Plan
from gonio.acquisition.planner import make_plan
from gonio.devices.base import Pose
from gonio.devices.rig_model import RigModel
from gonio.reconstruction.geometry import geometric_valid_mask
from gonio.reconstruction.sampling import sample_cells

RATE = 0.01  # the rate of the shared ``reference_plan`` (tests/conftest.py)


@pytest.fixture(scope="module")
def valid():
    return geometric_valid_mask()


def test_counts_are_exact(reference_plan, valid, reference_rig):
    plan, rig = reference_plan, reference_rig
    c = plan.counts
    assert c["valid"] == int(valid.sum())
    assert c["sampled"] == int(round(RATE * valid.sum()))
    assert c["planned"] + c["unreachable"] == c["sampled"]
    assert c["planned"] == len(plan) and c["unreachable"] > 0
    # The planned cells are the drawn ones the rig can reach, each once; the dropped ones it cannot reach.
    drawn = sample_cells(valid, RATE, seed=3, block=(10, 10, 10))
    causes = rig.unreachable_causes(drawn)  # None: reachable (the rule of RigModel.reachable_mask)
    reachable = np.array([cause is None for cause in causes])
    assert np.array_equal(np.sort(plan.cells), drawn[reachable])
    assert c["unreachable"] == int((~reachable).sum())
    assert plan.entry_ids.tolist() == list(range(len(plan)))


def test_every_pose_is_accepted_and_measures_its_cell(reference_plan, reference_rig):
    plan, rig = reference_plan, reference_rig
    poses = plan.poses()
    assert all(reason is None for reason in rig.check_poses(poses))
    assert np.array_equal(rig.cells_of_poses(poses), plan.cells)
    for i in (0, 1, len(plan) // 2, len(plan) - 1):  # the scalar forms too, through a Pose as a run sends it
        pose = Pose.from_degrees(plan.poses_deg[i])
        assert rig.check_pose(pose) is None
        assert rig.cell_of_pose(pose) == plan.cells[i]


def test_make_plan_refuses_bad_arguments():
    for kwargs in ({"rate": 0}, {"rate": 1.5}, {"rate": float("nan")}, {"rate": 0.01, "seed": -1},
                   {"rate": 0.01, "block": (10, 10)}, {"rate": 0.01, "exposure_ms": 0}):
        with pytest.raises(ValueError):
            make_plan(**kwargs)


def test_plan_on_another_rig_with_a_limit_on_a_grid_angle(monkeypatch):
    """A rig whose shadow limit lies exactly on a grid angle (theta_d = 3 deg) and a narrower sensor azimuth."""
    monkeypatch.setattr(planner, "full_grid_seconds", lambda *args, **kwargs: 1e6)  # not under test here
    data = RigModel.default().as_dict()
    data["min_arm_angle"] = 6.0
    data["axes"]["sensor_azimuth"].update(min=-120.0, max=100.0)
    other = RigModel.from_dict(data)
    plan = make_plan(0.001, rig=other)
    assert plan.counts["planned"] + plan.counts["unreachable"] == plan.counts["sampled"]
    poses = plan.poses()
    assert all(reason is None for reason in other.check_poses(poses))
    assert np.array_equal(other.cells_of_poses(poses), plan.cells)
    assert Plan.from_json(plan.to_json()).rig_model() == other


def test_an_auto_plans_budget_ratio_sets_its_time_bound():
    from gonio.acquisition.planner import PlanningError

    fixed = make_plan(0.01, seed=3, exposure_ms=10.0)
    for ratio in (1.0, 2.0):
        auto = make_plan(0.01, seed=3, exposure_budget=ratio)
        assert auto.to_dict()["exposure"] == "auto"
        assert abs(auto.estimated_seconds / fixed.estimated_seconds - ratio) < 1e-3
    with pytest.raises(PlanningError, match="exposure_budget .* out of range"):
        make_plan(0.01, seed=3, exposure_budget=0.1)
    with pytest.raises(PlanningError, match="for exposure 'auto'"):
        make_plan(0.01, seed=3, exposure_ms=10.0, exposure_budget=2.0)
