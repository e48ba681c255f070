"""A run's options and its reason, in a real store: bad options refused at create_run, a reason that ends.

The engine's side (a bad option stored before the check fails the run; a
failed run resumed and completed has no reason) is in ``test_engine.py``.
"""

from __future__ import annotations

import re

import pytest

from gonio.acquisition.planner import make_plan
from gonio.acquisition.run_options import RunOptionError, check_run_options
from gonio.acquisition.store import InvalidInput, Store


@pytest.fixture(scope="module")
def plan():
    data = make_plan(0.002, seed=3).to_dict()
    return dict(data, entries=data["entries"][:5])


@pytest.fixture
def store(tmp_path):
    with Store(tmp_path / "runs.sqlite") as s:
        yield s


@pytest.mark.parametrize("options, message", [
    ({"reference_every": "often"}, "run option reference_every 'often' is not a number; accepted: an integer from 0"),
    ({"saturation_retries": 2.5}, "run option saturation_retries 2.5 is not a whole number"),
    ({"saturation_retries": 31}, "saturation_retries 31 is out of range; accepted: an integer from 0 to 30"),
    ({"reference_every": True}, "reference_every True is not a number"),
    ({"reference_every": -1}, "reference_every -1 is out of range"),
    ({"exposure_ms": 0}, "exposure_ms 0 is out of range; accepted: a number > 0 and <= 3,600,000"),
    ({"exposure_ms": [100]}, "exposure_ms [100] is not a number"),
    ({"every": 10**400}, "every (an integer of about 401 digits) is out of range"),
    ({"every": 0}, "every 0 is out of range; accepted: an integer from 1"),
])
def test_bad_options_are_refused_naming_the_option_and_what_is_accepted(store, plan, options, message):
    with pytest.raises(RunOptionError, match=re.escape(message)):
        check_run_options(options)
    plan_id = store.add_plan(plan)
    with pytest.raises(InvalidInput, match=re.escape(message)):
        store.create_run(plan_id, "socket://127.0.0.1:1", options=options)
    assert store.list_runs() == []


def test_good_options_and_others_are_kept(store, plan):
    options = {"exposure_ms": 50.0, "reference_every": 0, "saturation_retries": 8.0, "every": 200,
               "note": "left alone", "reference_every_extra": "x"}
    assert check_run_options(options) is options and check_run_options(None) == {}
    run_id = store.create_run(store.add_plan(plan), "socket://127.0.0.1:1", options=options)
    assert store.get_run(run_id)["options"] == options


def test_a_reason_ends_when_the_run_runs_again(store, plan):
    run_id = store.create_run(store.add_plan(plan), "socket://127.0.0.1:1")
    store.set_state(run_id, "running")
    store.set_state(run_id, "failed", reason="DeviceTimeout: no reply")
    assert store.get_run(run_id)["reason"] == "DeviceTimeout: no reply"
    store.set_state(run_id, "running")  # resumed: the failure no longer holds
    assert store.get_run(run_id)["reason"] is None
    store.set_state(run_id, "running", reason="noted while running")  # the same state: only the reason
    store.set_state(run_id, "interrupted", reason="the service shut down")
    store.set_state(run_id, "running")
    store.set_state(run_id, "completed")
    run = store.get_run(run_id)
    assert run["state"] == "completed" and run["reason"] is None
    # leaving failed for anything but running keeps the reason unless a new one is given
    other = store.create_run(store.get_run(run_id)["plan_id"], "socket://127.0.0.1:1")
    store.set_state(other, "running")
    store.set_state(other, "failed", reason="DeviceFault: STALL")
    store.set_state(other, "aborted")
    assert store.get_run(other)["reason"] == "DeviceFault: STALL"
