"""gonio.sim: a simulated gonioreflectometer speaking protocol v1 (``docs/protocol.md``).

* :mod:`gonio.sim.rig` -- :class:`SimulatedRig`, the rig side as a pure state machine;
* :mod:`gonio.sim.optics` -- the sensor model turning a reflectance table into counts;
* :mod:`gonio.sim.server` -- one client at a time over a TCP socket or a pty;
* :mod:`gonio.sim.launch` -- start ``gonio sim`` in a child process and read its address.

The command is ``gonio sim`` (or ``python -m gonio.sim``).
"""
