"""A run's readings without a device: a plan walked in-process through the simulator's sensor and the run's policy.

``gonio demo`` measures a table through the simulator over the serial
protocol, which takes half a minute at 5 %.  A study of the exposure policy
or of the noise-aware reconstruction needs the same readings many times, so
:func:`offline_readings` makes them in-process in a few seconds, the way
:class:`~gonio.acquisition.run_loop.RunLoop` takes them:

- a lamp reference and a lamp-off dark exposure at the start
  (:meth:`Calibration.take <gonio.devices.calibration.Calibration.take>`,
  as the run takes them), a fresh reference every ``reference_every`` readings (after which the policy
  forgets its prediction and starts the next entry with a pre-exposure);
- every plan entry in plan order at the exposures its
  :class:`~gonio.acquisition.exposure.ExposurePolicy` chooses (fixed, or
  auto within the plan's time budget: pre-exposure, longer re-measure,
  a quarter of the exposure while saturated), through the one loop every
  run path shares (:func:`~gonio.acquisition.exposure.expose_entry`);
- each kept reading calibrated as the run stores it
  (:func:`~gonio.devices.sensor.calibrated`: the reflectance and its sd).

The counts come from the simulator's own sensor
(:class:`gonio.sim.optics.Optics`) with the noise stream ``gonio sim
--seed SEED`` draws from, in the same order, and are rounded to the 12
significant digits the protocol carries.  So a plan read here gives the
readings a ``gonio demo`` / ``gonio acquire`` run of that plan on
``gonio sim --speed 0 --seed SEED`` stores, without the link, the moves
and the lamp drift (the lamp is steady here)::

    plan = make_plan(0.05, seed=0)                        # auto exposure, the reference rig
    readings = offline_readings(material_table("merl/chrome-steel"), plan)
    cells, values, sigma = readings.usable()              # each cell once, saturated ones left out
    table = reconstruct(cells, values, sigma=sigma)

:class:`PlannedReadings` is the same as ``readings=`` of
:func:`gonio.reconstruction.trial.run_trial`, which ``gonio trial --sensor
default --exposure auto`` uses with the simulator seed of ``gonio demo``
(0): ``gonio trial --seed N`` reads what ``gonio demo --seed N`` stores at
the same rate, reading for reading.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..devices.base import Pose, Reading
from ..devices.calibration import Calibration
from ..devices.kinematics import cos_theta_i
from ..devices.protocol import Flag, format_number
from ..devices.sensor import calibrated
from ..reconstruction.readings import combine_readings
from .estimate import DEFAULT_EXPOSURE_MS
from .exposure import ExposurePolicy, expose_entry, exposure_options
from .run_loop import DEFAULT_REFERENCE_EVERY, DEFAULT_SATURATION_RETRIES

__all__ = ["OfflineReadings", "PlannedReadings", "offline_readings"]


@dataclass
class OfflineReadings:
    """The kept reading of every plan entry, in plan order, and what the exposures cost.

    ``cells`` int64 ``(n,)``; ``values`` and ``sigma`` float ``(n, 3)``, NaN
    for a reading that stayed saturated (the run stores no reflectance for
    it); ``exposure_ms`` ``(n,)`` of the kept readings; ``counters`` the
    policy's (pre-exposures, re-measures, exposures, exposure seconds);
    ``rig_seconds`` the plan's moves plus every exposure and readout.
    """

    cells: np.ndarray
    values: np.ndarray
    sigma: np.ndarray
    exposure_ms: np.ndarray
    counters: dict = field(default_factory=dict)
    rig_seconds: float = 0.0

    def usable(self):
        """``(cells, values, sigma)`` as a reconstruction takes them: saturated readings left out, each cell once."""
        keep = np.isfinite(self.values).all(axis=1)
        return combine_readings(self.cells[keep], self.values[keep], self.sigma[keep])


class _Sensor:
    """The simulator's sensor at the arms' pose, answering as a device's ``set_lamp``, ``measure`` and
    ``reference`` do (so :meth:`Calibration.take <gonio.devices.calibration.Calibration.take>` reads it as it
    reads a rig)."""

    def __init__(self, optics):
        self.optics = optics
        self.pose = None
        self.lamp_on = True

    def _read(self, exposure_ms, reference):
        counts, saturated = self.optics.read(self.pose, exposure_ms, 1, self.lamp_on, 0.0, reference)
        optics = self.optics
        return Reading(counts=tuple(float(format_number(c)) for c in counts), dark=float(format_number(optics.dark)),
                       full_well=float(format_number(optics.full_well)), exposure_ms=float(exposure_ms), gain=1,
                       flags=Flag.SATURATED if saturated else Flag(0))

    def set_lamp(self, on):
        self.lamp_on = bool(on)

    def measure(self, exposure_ms):
        return self._read(exposure_ms, False)

    def reference(self, exposure_ms):
        return self._read(exposure_ms, True)


def offline_readings(table, plan, *, seed=0, noise=True, options=None, reference_every=DEFAULT_REFERENCE_EVERY,
                     saturation_retries=DEFAULT_SATURATION_RETRIES, sensor=None):
    """The readings a run of ``plan`` on the simulator of ``table`` would store (module docstring).

    Parameters
    ----------
    table : float array ``(90, 90, 180, 3)``
        The material the simulated sensor sees.
    plan : :class:`~gonio.acquisition.plan.Plan`
        Its entries, order, poses, rig and exposure policy.
    seed : int
        The simulator's seed (``gonio sim --seed``): the noise stream.
    noise : bool
        False: noise-free counts (``gonio sim --no-noise``).
    options : dict, optional
        Run options that override the plan's exposure (``exposure``,
        ``max_exposure_ms``, ``exposure_target``), as a run's do.
    reference_every, saturation_retries : int
        As the run's settings (:class:`~gonio.acquisition.run_loop.RunSettings`).
    sensor : :class:`~gonio.devices.sensor.SensorModel`, optional
        The noise figures each reading's sd is computed with (default: the
        plan's rig's, as the run engine takes them).

    Returns an :class:`OfflineReadings`.
    """
    from ..sim.optics import Optics

    rig = plan.rig_model()
    sensor = rig.sensor if sensor is None else sensor
    noise_stream = np.random.SeedSequence(int(seed)).spawn(2)[0]  # the simulator's (its faults take the other)
    device = _Sensor(Optics(np.asarray(table, dtype=float), rig, noise=noise, rng=np.random.default_rng(noise_stream)))
    spec = exposure_options(options, plan.to_dict(), DEFAULT_EXPOSURE_MS)
    entries = plan.entries
    cells = np.array([int(e["cell"]) for e in entries], dtype=np.int64)
    policy = ExposurePolicy(spec, len(entries), cells=cells.tolist())
    values = np.full((cells.size, 3), np.nan)
    sigma = np.full((cells.size, 3), np.nan)
    exposure_ms = np.zeros(cells.size)
    reference = spec.reference_target()
    calibration = Calibration.take(device, spec.exposure_ms, dark=True, **reference)
    since_reference = 0
    for i, entry in enumerate(entries):
        if reference_every and since_reference >= reference_every:
            calibration = Calibration.take(device, spec.exposure_ms, **reference)
            policy.forget()
            since_reference = 0
        pose = Pose.from_degrees(entry["pose_deg"])
        device.pose = pose
        policy.begin_entry(entry["pose_deg"], entry["cell"])
        reading = expose_entry(device.measure, policy, saturation_retries)
        rho, sd = calibrated(reading, calibration, cos_theta_i(pose), sensor)
        if rho is not None:
            values[i], sigma[i] = rho, sd
        exposure_ms[i] = reading.exposure_ms
        since_reference += 1
    counters = policy.counters()
    moves = float(plan.travel_saved.get("planned_seconds", 0.0))
    return OfflineReadings(cells, values, sigma, exposure_ms, counters, moves + counters["exposure_seconds"])


class PlannedReadings:
    """``readings=`` of :func:`~gonio.reconstruction.trial.run_trial`: a plan's cells read by :func:`offline_readings`.

    ``plan`` must be made from the trial's draw (the same rate, seed and
    block, on the rig whose reach the trial measures): called with the
    trial's measurable cells it reads the plan's entries (which a plan
    takes from those cells) and returns ``(cells, values, sigma, extra)``
    with each cell once and the saturated readings left out; ``extra`` says
    ``exposure`` ``"auto"`` (or the plan's fixed ms), ``mean_exposure_ms``
    of the kept readings, ``median_sigma`` (median relative sd),
    ``rig_hours`` and the policy's ``exposures`` counters.
    """

    def __init__(self, table, plan, *, seed=0, **run_settings):
        self.table, self.plan, self.seed, self.run_settings = table, plan, int(seed), run_settings

    def __call__(self, cells):
        planned = np.asarray(self.plan.cells, dtype=np.int64)
        missing = np.setdiff1d(planned, np.asarray(cells, dtype=np.int64))
        if missing.size:
            raise ValueError(f"{missing.size:,} of the plan's {planned.size:,} cells are not among the trial's "
                             "sampled cells: plan with the trial's rate, seed and block on the rig it measures")
        readings = offline_readings(self.table, self.plan, seed=self.seed, **self.run_settings)
        cells, values, sigma = readings.usable()
        if cells.size == 0:
            raise ValueError("every reading of the plan stayed saturated: no reflectance to reconstruct from")
        relative = sigma / np.maximum(np.abs(values), 1e-12)
        kept = np.isfinite(readings.values).all(axis=1)
        extra = dict(exposure="auto" if self.plan.auto_exposure else float(self.plan.exposure_ms),
                     mean_exposure_ms=float(readings.exposure_ms[kept].mean()),
                     median_sigma=float(np.median(relative)), rig_hours=readings.rig_seconds / 3600.0,
                     exposures=readings.counters)
        return cells, values, sigma, extra
