"""The simulated sensor: a reflectance table turned into raw counts.

For the pose the arms are at, the cell is ``rig.cell_of_pose(pose)`` (the
nearest grid point) and, per channel c (docs/protocol.md, section 6)::

    MEAS:  counts_c = dark + gain * exposure_ms * lamp_c(t) * rho_c * cos(theta_i)  (+ noise)
    REF:   counts_c = dark + gain * exposure_ms * lamp_c(t)                          (+ noise)

then clipped to ``[0, full_well]`` (a clipped channel sets ``SATURATED``).
With the lamp off the signal term is 0 (a dark reading).

Defaults (the simulator's documented sensor):

``lamp_c = 5000`` counts per ms at gain 1, every channel
    so ``REF 10`` at gain 1 reads 50,100 (the test vector of section 8).
``dark = 100`` counts
    a fixed bias, independent of exposure and gain, reported as ``DARK``
    exactly (it is the mean of the dark pixels; the noise is added on top).
``full_well = 1,000,000`` counts
    the clipping level, reported as ``FULLWELL``.
Noise (unless disabled), Gaussian, one draw per channel per reading:
    variance = gain * signal + read_noise**2, with ``signal = counts - dark``
    before clipping: shot noise with 1 count = 1 electron at gain 1 (so the
    shot variance in counts is ``gain * signal``), plus read noise of
    ``read_noise = 5`` counts sd.  Relative sd at gain 1: 0.14 % at mid scale
    (500,000 counts), 1 % at 10,000 counts (e.g. reflectance 0.2/sr at
    normal incidence with a 10 ms exposure), 10 % at 100 counts.
Lamp drift:
    ``lamp_c(t) = lamp_c * (1 + drift * hours)`` with ``hours`` of the
    simulator's clock (default drift 0), floored at 0.

The noise is drawn from a seeded :class:`numpy.random.Generator`; the
arithmetic is done with Python floats (a reading is three numbers, numpy per
element would only cost time).
"""

from __future__ import annotations

import math

import numpy as np

from ..reconstruction.grid import TABLE_SHAPE
from ..reconstruction.sensor_noise import DEFAULT_DARK, DEFAULT_FULL_WELL, DEFAULT_LAMP, DEFAULT_READ_NOISE


def expected_sd(signal, gain=1, read_noise=DEFAULT_READ_NOISE):
    """Standard deviation (counts) of a reading whose signal above dark is ``signal`` counts."""
    return math.sqrt(max(gain * signal, 0.0) + read_noise**2)


class Optics:
    """Counts of ``MEAS`` and ``REF`` for a reflectance table on a rig model.

    ``table`` is a ``(90, 90, 180, 3)`` reflectance table (1/sr; negative =
    missing, read as 0).  ``rng`` is a :class:`numpy.random.Generator`
    (``None``: a fresh one seeded 0).
    """

    def __init__(self, table, rig, *, lamp=DEFAULT_LAMP, dark=DEFAULT_DARK, full_well=DEFAULT_FULL_WELL,
                 noise=True, read_noise=DEFAULT_READ_NOISE, drift=0.0, rng=None):
        from ..devices.kinematics import cos_theta_i

        table = np.asarray(table, dtype=float)
        if table.shape != TABLE_SHAPE:
            raise ValueError(f"a reflectance table has shape {TABLE_SHAPE}, got {table.shape}")
        self.flat = table.reshape(-1, 3)
        self.rig = rig
        self._cos_theta_i = cos_theta_i
        self.lamp = float(lamp)
        self.dark = float(dark)
        self.full_well = float(full_well)
        self.noise = bool(noise)
        self.read_noise = float(read_noise)
        self.drift = float(drift)
        self.rng = np.random.default_rng(0) if rng is None else rng
        self._last_pose = None
        self._last_cell = None

    # ------------------------------------------------------------------ model

    def lamp_level(self, hours):
        """Lamp output (counts per ms at gain 1) after ``hours`` of the simulator's clock."""
        return max(self.lamp * (1.0 + self.drift * hours), 0.0)

    def cell(self, pose):
        """Flat index of the table cell of ``pose`` (memoised for the last pose)."""
        if pose != self._last_pose:
            self._last_cell = int(self.rig.cell_of_pose(pose))
            self._last_pose = pose
        return self._last_cell

    def reflectance(self, pose):
        """``(rho_r, rho_g, rho_b)`` the sensor sees at ``pose`` (missing values read as 0)."""
        try:
            cell = self.cell(pose)
        except ValueError:  # no half vector (opposite arms): nothing reaches the sensor
            return (0.0, 0.0, 0.0)
        r, g, b = self.flat[cell].tolist()
        return (r if r > 0 else 0.0, g if g > 0 else 0.0, b if b > 0 else 0.0)

    def signal(self, pose, exposure_ms, gain, lamp_on, hours, reference=False):
        """Noise-free counts above dark, per channel."""
        if not lamp_on:
            return (0.0, 0.0, 0.0)
        scale = gain * exposure_ms * self.lamp_level(hours)
        if reference:
            return (scale, scale, scale)
        scale *= max(float(self._cos_theta_i(pose)), 0.0)
        return tuple(scale * rho for rho in self.reflectance(pose))

    # ------------------------------------------------------------------ readings

    def read(self, pose, exposure_ms, gain, lamp_on, hours, reference=False):
        """``(counts, saturated)``: three raw counts (dark included) and whether one clipped."""
        signal = self.signal(pose, exposure_ms, gain, lamp_on, hours, reference)
        dark, full = self.dark, self.full_well
        if self.noise:
            z = self.rng.standard_normal(3).tolist()
            read2 = self.read_noise * self.read_noise
            counts = [dark + s + math.sqrt(gain * s + read2) * n for s, n in zip(signal, z)]
        else:
            counts = [dark + s for s in signal]
        saturated = False
        for i, c in enumerate(counts):
            if c >= full:
                counts[i] = full
                saturated = True
            elif c < 0.0:
                counts[i] = 0.0
        return tuple(counts), saturated
