"""Calibration of readings into reflectance (``gonio.devices.calibration``), from readings made by hand.

What a reference reading and a measurement turn into (protocol.md section 6)
and what cannot be turned into reflectance; the round trip through a real
simulator is ``test_serial_rig_sim.py``'s.
"""

from __future__ import annotations

import numpy as np
import pytest

from gonio.devices.base import Reading
from gonio.devices.calibration import Calibration, CalibrationError, check_dark, reflectance
from gonio.devices.protocol import Flag


def _reading(counts, exposure_ms=10.0, gain=1, flags=None, dark=100.0):
    return Reading(tuple(counts), dark, 1e6, exposure_ms, gain, Flag.NONE if flags is None else flags, 0.0)


def test_reflectance_follows_protocol_section_6():
    calibration = Calibration(_reading((50100, 25100, 10100)))
    rho = reflectance(_reading((2600, 1350, 600), dark=100), calibration, 0.5)
    np.testing.assert_allclose(rho, [2500 / (50000 * 0.5), 1250 / (25000 * 0.5), 500 / (10000 * 0.5)])
    # rescale=True scales the reference linearly with gain * exposure
    rho2 = reflectance(_reading((100 + 2 * 2500 * 2, 100, 100), exposure_ms=20, gain=2), calibration, 0.5,
                       rescale=True)
    assert rho2[0] == pytest.approx(rho[0], rel=1e-12)


def test_reflectance_refuses_what_it_cannot_turn_into_reflectance():
    calibration = Calibration(_reading((50100, 50100, 50100)))
    with pytest.raises(CalibrationError, match="saturated"):
        reflectance(_reading((1e6, 2, 3), flags=Flag.SATURATED), calibration, 1.0)
    with pytest.raises(CalibrationError, match="same exposure and gain"):
        reflectance(_reading((200, 200, 200), exposure_ms=5), calibration, 1.0)
    with pytest.raises(CalibrationError, match="same exposure and gain"):
        reflectance(_reading((200, 200, 200), gain=2), calibration, 1.0)
    for bad in (0.0, -0.2, float("nan")):
        with pytest.raises(CalibrationError, match="above the sample"):
            reflectance(_reading((200, 200, 200)), calibration, bad)
    with pytest.raises(CalibrationError, match="saturated"):
        Calibration(_reading((1e6, 1e6, 1e6), flags=Flag.SATURATED))
    with pytest.raises(CalibrationError, match="is the lamp on"):
        Calibration(_reading((100, 100, 100)))


def test_the_dark_check_refuses_a_light_leak_and_names_it():
    check_dark(_reading((100.0, 2600.0, 99.7), dark=100.0))  # within DARK_TOLERANCE (1 %) of full well
    with pytest.raises(CalibrationError, match=r"lamp off the sensor read \(100.0, 20100.0, 100.0\).*light leak"):
        check_dark(_reading((100.0, 20100.0, 100.0), dark=100.0))
    with pytest.raises(CalibrationError, match="off by more than 1000 counts"):  # the tolerance: a share of full well
        check_dark(_reading((100.0, 2600.0, 99.7), dark=100.0), tolerance=0.001)
