"""Start ``gonio sim`` in a child process and learn its address: for tests, benches and demos.

::

    from gonio.sim.launch import simulator

    with simulator("glossy-plastic", "--speed", "0", "--seed", "3") as (proc, url):
        rig = SerialRig(url)          # socket://127.0.0.1:PORT (or /dev/pts/N with pty=True)
        ...

:func:`start_simulator` runs ``python -P -m gonio sim --material
MATERIAL [EXTRA...]`` (adding ``--listen socket://127.0.0.1:0``, or
``--pty``, unless the extra arguments already say where to listen), waits
for its one ``listening on ADDRESS`` line on stdout and returns the process
and the address.  The child's stderr goes to a temporary file (it can never
block on a full pipe); :func:`stderr_text` reads it, and a failure to start
raises :class:`SimulatorStartError` with it.  :func:`stop_simulator` sends
SIGTERM, waits, and kills if needed; the :func:`simulator` context manager
always does so on exit (and simulators still running when the interpreter
exits are stopped then).  The child gets ``--until-stdin-closes`` and a pipe
as its stdin that nobody writes to, so it also ends when this process dies
without stopping it (a ``kill -9``, a crash).
"""

from __future__ import annotations

import atexit
import contextlib
import os
import select
import subprocess
import tempfile
import time

from ..devices.affinity import pin
from ..errors import GonioError
from ..self_command import gonio_command

LISTENING = "listening on "
#: Seconds to wait for the ``listening on`` line (building a built-in table takes ~1-2 s).
START_TIMEOUT = 60.0


#: Simulators started here and not stopped yet; stopped at interpreter exit if the caller forgot.
_RUNNING = set()


@atexit.register
def _stop_leftovers():
    for proc in list(_RUNNING):
        stop_simulator(proc, timeout=2.0)


class SimulatorStartError(GonioError, RuntimeError):
    """The simulator exited or stayed silent before announcing its address."""


def stderr_text(proc):
    """What the simulator process has written to stderr so far ('' if not started here)."""
    log = getattr(proc, "stderr_log", None)
    if log is None:
        return ""
    try:
        log.flush()
        log.seek(0)
        return log.read().decode("utf-8", errors="replace")
    except (OSError, ValueError):
        return ""


def _command(material, extra_args, pty):
    args = [str(a) for a in extra_args]
    command = gonio_command("sim", "--material", material, *args)
    if "--until-stdin-closes" not in args:
        command.append("--until-stdin-closes")  # ends with us: we hold its stdin pipe
    if "--listen" not in args and "--pty" not in args and not any(a.startswith("--listen=") for a in args):
        command += ["--pty"] if pty else ["--listen", "socket://127.0.0.1:0"]
    return command


def _read_line(proc, timeout):
    """The first stdout line of ``proc`` (text, without the newline), or None (EOF or timeout)."""
    fd = proc.stdout.fileno()
    deadline = time.monotonic() + timeout
    data = b""
    while b"\n" not in data:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return None
        ready, _, _ = select.select([fd], [], [], remaining)
        if not ready:
            continue
        chunk = os.read(fd, 4096)
        if not chunk:
            return None
        data += chunk
    return data.split(b"\n", 1)[0].decode("utf-8", errors="replace").strip()


def start_simulator(material="glossy-plastic", *extra_args, pty=False, timeout=START_TIMEOUT, env=None, cpu=None):
    """Start ``gonio sim``; ``(Popen, address)`` once it listens.

    ``cpu``: run the simulator on that CPU only (:func:`gonio.devices.affinity.pin`;
    pin the thread that talks to it there too).

    ``address`` is ``socket://127.0.0.1:PORT`` (the real port) or the pty's
    device path.  ``extra_args`` are further ``gonio sim`` options (strings
    or numbers), e.g. ``"--speed", 0, "--seed", 3``.  Raises
    :class:`SimulatorStartError` (with the child's stderr) if the process
    exits or prints nothing usable within ``timeout`` seconds; it is killed
    then.  Stop it with :func:`stop_simulator` (or use :func:`simulator`).
    """
    command = _command(material, extra_args, pty)
    log = tempfile.TemporaryFile()
    proc = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log, env=env)
    proc.stderr_log = log
    _RUNNING.add(proc)
    pin(proc.pid, cpu)
    try:
        line = _read_line(proc, timeout)
    except BaseException:
        stop_simulator(proc)
        raise
    if line is None or not line.startswith(LISTENING):
        exited = proc.poll()
        if line is None and exited is None:  # stdout closed or silent: give an exiting process a moment
            try:
                exited = proc.wait(0.5)
            except subprocess.TimeoutExpired:
                pass
        stop_simulator(proc)
        if line is None:
            what = (f"exited with status {exited}" if exited is not None
                    else f"did not announce its address within {timeout:g} s")
        else:
            what = f"printed {line!r} instead of '{LISTENING}ADDRESS'"
        message = (f"simulator {what}\n  command: {' '.join(command)}\n  stderr:\n"
                   + (stderr_text(proc).rstrip() or "    (empty)"))
        log.close()
        raise SimulatorStartError(message)
    return proc, line[len(LISTENING):]


def stop_simulator(proc, timeout=5.0):
    """SIGTERM the simulator, wait up to ``timeout`` s, SIGKILL if needed; its exit status."""
    _RUNNING.discard(proc)
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    for pipe in (proc.stdin, proc.stdout):
        if pipe is not None:
            pipe.close()
    return proc.returncode


@contextlib.contextmanager
def simulator(material="glossy-plastic", *extra_args, pty=False, timeout=START_TIMEOUT, env=None, cpu=None):
    """Context manager around :func:`start_simulator`: yields ``(Popen, address)``, always stops it."""
    proc, address = start_simulator(material, *extra_args, pty=pty, timeout=timeout, env=env, cpu=cpu)
    try:
        yield proc, address
    finally:
        stop_simulator(proc)
        log = getattr(proc, "stderr_log", None)
        if log is not None:
            log.close()


__all__ = ["SimulatorStartError", "simulator", "start_simulator", "stderr_text", "stop_simulator"]
