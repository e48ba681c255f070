"""The devices a service knows: rigs registered by port, and simulators it launches and owns.

Devices are registered in the store and referred to by runs as
``device:ID``; :meth:`DeviceRegistry.open_device`, the run engine's device
factory, resolves that to the device's port when the run opens it, so a
simulator relaunched on another port after a restart still serves its runs.
A simulator device is a ``gonio sim`` process the service launched and
owns: stopped at shutdown, relaunched at the next start, and killed at the
next start if a crash left it behind (its pid is kept in
``DB.d/simulators.json``)::

    registry = DeviceRegistry(data_dir, rig=RigModel.default(), closing=threading.Event())
    registry.open(store)                       # relaunches the stored simulators
    state = registry.add(simulator={"material": "glossy-plastic", "speed": 0.0})
    registry.view(state, busy={})["status"]    # 'ready'
    registry.close()                           # stops them
"""

from __future__ import annotations

import json
import logging
import os
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from ..devices.affinity import companion_cpu, pin
from ..devices.base import DeviceConnectionError
from ..files import write_atomic
from .errors import ServiceError, UnknownDevice

log = logging.getLogger(__name__)

#: Seconds a run waits for its simulator device to (re)start before it fails.
SIMULATOR_WAIT_S = 60.0
#: How a run's ``device`` field names a registered device: ``device:ID``.
DEVICE_PREFIX = "device:"


@dataclass
class DeviceState:
    """A registered device as the service sees it now."""

    id: int
    kind: str
    spec: dict
    created: float
    url: str | None = None
    status: str = "registered"
    error: str | None = None
    proc: object = None
    ready: threading.Event = field(default_factory=threading.Event)
    lock: threading.Lock = field(default_factory=threading.Lock)


def device_id_of(device):
    """The device id of a run's ``device`` field (``device:3`` -> 3), or None for a bare port URL."""
    text = str(device)
    if text.startswith(DEVICE_PREFIX):
        try:
            return int(text[len(DEVICE_PREFIX):])
        except ValueError:
            return None
    return None


class DeviceRegistry:
    """The registered devices of one service, and the simulator processes it owns.

    Parameters
    ----------
    data_dir : path
        The service's ``DB.d/`` (the simulators' pids are kept there).
    rig : RigModel
        The rig geometry the devices are opened with.
    closing : threading.Event
        Set when the service shuts down: a simulator that finishes starting then is stopped at once.
    simulator_args : sequence of str
        Extra ``gonio sim`` arguments for every simulator launched (tests).
    """

    def __init__(self, data_dir, *, rig, closing, simulator_args=()):
        self.data_dir = Path(data_dir)
        self.rig = rig
        self.closing = closing
        self.simulator_args = tuple(str(a) for a in simulator_args)
        self.store = None
        self._devices: dict[int, DeviceState] = {}
        self._lock = threading.Lock()
        #: Simulators run here, and a run thread opening one moves here too (gonio/devices/affinity.py).
        self.simulator_cpu = companion_cpu()

    # ------------------------------------------------------------------ life cycle

    def open(self, store):
        """Kill simulators a crash left behind, then load the store's devices (simulators relaunch in threads)."""
        self.store = store
        self._reap_leftover_simulators()
        for record in store.list_devices():
            state = DeviceState(record["id"], record["kind"], record["spec"], record["created"])
            if state.kind == "port":
                state.url = state.spec["url"]
                state.ready.set()
            else:
                state.status = "starting"
                threading.Thread(target=self._launch, args=(state,), name=f"gonio-sim-{state.id}",
                                 daemon=True).start()
            self._devices[state.id] = state
        return self

    def close(self):
        """Stop the simulators this service owns (they are relaunched at the next start)."""
        for state in list(self._devices.values()):
            if state.proc is not None:
                self._stop_simulator(state)
        self._write_pids()

    # ------------------------------------------------------------------ simulator processes

    def _pid_file(self):
        return self.data_dir / "simulators.json"

    def _write_pids(self):
        procs = [(s.id, s.proc) for s in list(self._devices.values())]  # read once: close() may clear one now
        pids = {str(i): proc.pid for i, proc in procs if proc is not None and proc.poll() is None}
        try:
            write_atomic(self._pid_file(), json.dumps(pids))
        except OSError:
            log.exception("could not record the simulators' pids")

    def _reap_leftover_simulators(self):
        """Kill simulators a crashed service left running (pid recorded and still a ``gonio sim``).

        A fallback: a simulator ends by itself once the service that started
        it dies (``gonio.sim.launch``: it watches the end of its stdin pipe).
        """
        try:
            pids = json.loads(self._pid_file().read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return
        for pid in pids.values() if isinstance(pids, dict) else ():
            try:
                with open(f"/proc/{int(pid)}/cmdline", "rb") as f:
                    command = f.read().split(b"\0")
            except (OSError, ValueError):
                continue
            if b"gonio" in command and b"sim" in command:
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except OSError:
                    pass

    def _simulator_command(self, spec):
        args = ["--speed", repr(float(spec.get("speed", 0.0))), "--seed", str(int(spec.get("seed", 0)))]
        if not spec.get("noise", True):
            args.append("--no-noise")
        return [*args, *self.simulator_args]

    def _launch(self, state):
        """Start the simulator of a device (blocking, a few seconds); sets its status and url."""
        from ..sim.launch import SimulatorStartError, start_simulator

        with state.lock:
            state.ready.clear()
            state.status, state.error = "starting", None
            try:
                proc, url = start_simulator(state.spec["material"], *self._simulator_command(state.spec),
                                            cpu=self.simulator_cpu)
            except (SimulatorStartError, OSError) as error:
                state.status, state.error, state.url, state.proc = "failed", str(error), None, None
                log.error("simulator of device %s did not start: %s", state.id, error)
            else:
                state.proc, state.url, state.status = proc, url, "ready"
                if self.closing.is_set():  # shut down while it was starting
                    self._stop_simulator(state)
            finally:
                state.ready.set()
        self._write_pids()
        return state

    def _stop_simulator(self, state):
        from ..sim.launch import stop_simulator

        proc, state.proc = state.proc, None
        if proc is not None:
            try:
                stop_simulator(proc)
            except Exception:
                log.exception("could not stop the simulator of device %s", state.id)
            log_file = getattr(proc, "stderr_log", None)
            if log_file is not None:
                log_file.close()
        state.status = "stopped"

    # ------------------------------------------------------------------ opening a device for a run

    def _url_of(self, state):
        """The port of a device for a run about to open it: a dead simulator is relaunched first."""
        if state.kind == "port":
            return state.url
        if not state.ready.wait(SIMULATOR_WAIT_S):
            raise DeviceConnectionError(f"the simulator of device {state.id} did not start within "
                                        f"{SIMULATOR_WAIT_S:g} s")
        if not self.closing.is_set() and (state.proc is None or state.proc.poll() is not None):
            self._launch(state)
        if state.status != "ready":
            raise DeviceConnectionError(f"the simulator of device {state.id} is {state.status}: "
                                        f"{(state.error or '').splitlines()[0] if state.error else 'not running'}")
        return state.url

    def open_device(self, device):
        """The engine's device factory: ``device:ID`` -> the device's port, else the port URL itself.

        Called in the run's thread; for a simulator it pins that thread to the simulator's CPU.
        """
        from ..devices.serial_rig import SerialRig

        device_id = device_id_of(device)
        if device_id is None:
            return SerialRig(device, rig=self.rig)
        state = self._devices.get(device_id)
        if state is None:
            raise DeviceConnectionError(f"device {device_id} is not registered with this service")
        url = self._url_of(state)
        if state.kind != "port":
            pin(0, self.simulator_cpu)  # called in the run's thread: it goes next to its simulator
        return SerialRig(url, rig=self.rig)

    # ------------------------------------------------------------------ registering and views

    def get(self, device_id):
        """The device's :class:`DeviceState`; :class:`~gonio.api.errors.UnknownDevice` (404) if none."""
        state = self._devices.get(device_id)
        if state is None:
            raise UnknownDevice(device_id)
        return state

    def view(self, state, busy):
        """The ``DeviceOut`` answer of a device; ``busy`` maps device ids to the run using each."""
        status = state.status
        if state.kind == "simulator" and status == "ready" and state.proc is not None and state.proc.poll() is not None:
            status = "stopped"
        return {"id": state.id, "kind": state.kind, "url": state.url, "status": status, "error": state.error,
                "simulator": dict(state.spec) if state.kind == "simulator" else None,
                "pid": state.proc.pid if state.proc is not None else None,
                "busy_run": busy.get(state.id), "created": state.created}

    def views(self, busy):
        """Every device's view, by id."""
        return [self.view(s, busy) for s in sorted(self._devices.values(), key=lambda s: s.id)]

    def add(self, url=None, simulator=None):
        """Register a port URL, or launch a simulator and register it once it listens (blocking); its state."""
        if url is not None:
            with self._lock:
                for other in self._devices.values():
                    if other.kind == "port" and other.spec.get("url") == url:
                        raise ServiceError(409, f"port {url} is already registered as device {other.id}; "
                                                "use that device id")
                device_id = self.store.add_device("port", {"url": url})
                state = DeviceState(device_id, "port", {"url": url}, time.time(), url=url)
                state.ready.set()
                self._devices[device_id] = state
            return state
        spec = dict(simulator)
        probe = DeviceState(0, "simulator", spec, time.time())
        self._launch(probe)
        if probe.status != "ready":
            message = (probe.error or "").strip().splitlines()
            last = next((line.strip() for line in reversed(message) if line.strip()), "no output")
            raise ServiceError(422, f"the simulator for material {spec['material']!r} did not start: {last}")
        with self._lock:
            device_id = self.store.add_device("simulator", spec)
            probe.id = device_id
            self._devices[device_id] = probe
        self._write_pids()
        return probe


__all__ = ["DEVICE_PREFIX", "DeviceRegistry", "DeviceState", "SIMULATOR_WAIT_S", "device_id_of"]
