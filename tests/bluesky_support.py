"""Shared parts of the Bluesky scan tests: the simulator process, a RunEngine, its ophyd-async devices, documents.

Import only after ``pytest.importorskip("bluesky")`` (the test command
installs ``gonio[bluesky]``; CI never skips).  The fixtures are module
scoped: a test file gets one simulator and one connected rig, and the
scan tests' two plans.
"""

from __future__ import annotations

import pytest
from bluesky import RunEngine
from bluesky.run_engine import call_in_bluesky_event_loop

from gonio.acquisition.planner import make_plan
from gonio.bluesky.rig_devices import connect_rig
from gonio.sim.launch import simulator

#: The simulator's material.
MATERIAL = "glossy-plastic"


@pytest.fixture(scope="module")
def plan():
    return make_plan(0.0002, seed=5)  # ~180 reachable entries, auto exposure


@pytest.fixture(scope="module")
def small_plan():
    return make_plan(0.0001, seed=6, exposure_ms=10.0)  # ~90 entries, fixed exposure


@pytest.fixture(scope="module")
def sim():
    with simulator(MATERIAL, "--speed", "0", "--no-noise") as (_, url):
        yield url


@pytest.fixture(scope="module")
def RE():
    return RunEngine(context_managers=[])


@pytest.fixture(scope="module")
def rig(RE, sim):
    devices = call_in_bluesky_event_loop(connect_rig(sim))
    yield devices
    devices.close()


class Documents:
    """Every document of a run, in order (a second callback beside gonio's)."""

    def __init__(self):
        self.docs = []

    def __call__(self, name, doc):
        self.docs.append((name, doc))

    def _streams(self):
        return {doc["uid"]: doc["name"] for name, doc in self.docs if name == "descriptor"}

    def events(self, stream):
        """The events of ``stream`` (a step scan's)."""
        streams = self._streams()
        return [doc for name, doc in self.docs if name == "event" and streams[doc["descriptor"]] == stream]

    def pages(self, stream):
        """The event pages of ``stream`` (a fly scan's)."""
        streams = self._streams()
        return [doc for name, doc in self.docs if name == "event_page" and streams[doc["descriptor"]] == stream]

    def page_values(self, stream, key):
        """Every value of data key ``key`` over the event pages of ``stream``, in order."""
        return [value for page in self.pages(stream) for value in page["data"][key]]
