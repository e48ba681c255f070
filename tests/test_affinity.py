"""gonio/devices/affinity.py: a local simulator and the thread talking to it on one CPU."""

import os
import threading

import pytest

from gonio.devices.affinity import companion_cpu, pin
from gonio.sim.launch import simulator

needs_two_cpus = pytest.mark.skipif(not hasattr(os, "sched_getaffinity") or len(os.sched_getaffinity(0)) < 2,
                                    reason="CPU affinity needs Linux and two usable CPUs")


@needs_two_cpus
def test_the_companion_cpu_is_one_this_process_may_use():
    cpu = companion_cpu()
    assert cpu in os.sched_getaffinity(0)


@needs_two_cpus
def test_pinning_a_thread_leaves_the_rest_of_the_process_alone():
    cpu, before, seen = companion_cpu(), os.sched_getaffinity(0), {}

    def body():
        seen["pinned"] = pin(0, cpu)
        seen["mask"] = os.sched_getaffinity(0)

    thread = threading.Thread(target=body)
    thread.start()
    thread.join()
    assert seen == {"pinned": True, "mask": {cpu}}
    assert os.sched_getaffinity(0) == before  # the main thread may still run anywhere


@needs_two_cpus
def test_a_simulator_started_with_a_cpu_runs_there_only():
    cpu = companion_cpu()
    with simulator("glossy-plastic", "--speed", "0", cpu=cpu) as (proc, _):
        assert os.sched_getaffinity(proc.pid) == {cpu}


def test_no_cpu_or_a_gone_process_is_not_an_error():
    assert pin(0, None) is False
    assert pin(2**22 + 12345, 0) is False  # no such process


@needs_two_cpus
def test_a_server_thread_leaves_the_companion_cpu_to_run_threads_and_simulators():
    from gonio.devices.affinity import leave_companion_cpu

    cpu, seen = companion_cpu(), {}

    def server():
        seen["left"] = leave_companion_cpu()
        child = threading.Thread(target=lambda: seen.update(child=os.sched_getaffinity(0)))
        child.start()
        child.join()
        seen["self"] = os.sched_getaffinity(0)

    thread = threading.Thread(target=server)
    thread.start()
    thread.join()
    assert seen["left"] is True and cpu not in seen["self"] and seen["self"]
    assert seen["child"] == seen["self"]  # what it starts keeps off that CPU too
