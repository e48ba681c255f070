"""How stored rows read back: the dicts and arrays the store returns."""

from __future__ import annotations

import numpy as np

from gonio.acquisition.store import rows

READING = (3, 1, 5, 17, 1.0, 2.0, 3.0, 4.0, 10.0, 20.0, 30.0, 100.0, 1e6, 10.0, 2, 4, 1.5, None, None, None,
           None, None, None)


def test_reading_dict_and_arrays():
    assert len(READING) == len(rows.READING_COLUMNS)
    assert rows.reading_dict(READING) == {
        "id": 3, "run_id": 1, "entry": 5, "cell": 17, "pose_deg": [1.0, 2.0, 3.0, 4.0],
        "counts": [10.0, 20.0, 30.0], "dark": 100.0, "full_well": 1e6, "exposure_ms": 10.0, "gain": 2,
        "flags": 4, "time": 1.5, "reflectance": None, "sigma": None}
    calibrated = READING[:-6] + (0.1, 0.2, 0.3, None, None, None)  # a version 2 reading: sigma unknown
    assert rows.reading_dict(calibrated)["reflectance"] == [0.1, 0.2, 0.3]
    assert rows.reading_dict(calibrated)["sigma"] is None
    with_sigma = READING[:-6] + (0.1, 0.2, 0.3, 0.01, 0.0, 0.03)
    assert rows.reading_dict(with_sigma)["sigma"] == [0.01, 0.0, 0.03]
    arrays = rows.reading_arrays([READING, calibrated, with_sigma])
    assert np.isnan(arrays["sigma"][:2]).all() and arrays["sigma"][2].tolist() == [0.01, 0.0, 0.03]
    arrays = rows.reading_arrays([READING, calibrated])
    assert arrays["ids"].dtype == arrays["gain"].dtype == np.int64 and arrays["ids"].tolist() == [3, 3]
    assert arrays["pose_deg"].shape == (2, 4) and arrays["pose_deg"].flags["C_CONTIGUOUS"]
    assert arrays["dark"].shape == (2,) and arrays["time"].tolist() == [1.5, 1.5]
    assert np.isnan(arrays["reflectance"][0]).all() and arrays["reflectance"][1].tolist() == [0.1, 0.2, 0.3]


def test_no_readings_are_empty_arrays_of_the_right_shape():
    arrays = rows.reading_arrays([])
    shapes = {key: value.shape for key, value in arrays.items()}
    assert shapes == {"ids": (0,), "entries": (0,), "cells": (0,), "pose_deg": (0, 4), "counts": (0, 3),
                      "dark": (0,), "full_well": (0,), "exposure_ms": (0,), "gain": (0,), "flags": (0,),
                      "time": (0,), "reflectance": (0, 3), "sigma": (0, 3)}


def test_run_device_calibration_and_event_dicts():
    run = rows.run_dict((1, 2, "sim:fabric", "paused", 10.0, 11.0, None, "operator", None, '{"exposure_ms": 10}'),
                        7, 60)
    assert run == {"id": 1, "plan_id": 2, "device": "sim:fabric", "state": "paused", "created": 10.0,
                   "started": 11.0, "finished": None, "reason": "operator", "reference": None,
                   "options": {"exposure_ms": 10}, "readings": 7, "planned": 60}
    assert rows.run_dict((1, 2, "d", "created", 1.0, None, None, None, None, ""), 0, 1)["options"] == {}
    assert rows.device_dict((1, 5.0, "port", '{"url": "/dev/ttyUSB0"}')) == {
        "id": 1, "created": 5.0, "kind": "port", "spec": {"url": "/dev/ttyUSB0"}}
    assert rows.calibration_dict((4, 1, 9.0, 10.0, 2, 5e5, 5.1e5, 5.2e5, 100.0)) == {
        "id": 4, "run_id": 1, "time": 9.0, "exposure_ms": 10.0, "gain": 2, "ref": [5e5, 5.1e5, 5.2e5], "dark": 100.0}
    assert rows.event_dict((8, None, 3.0, "service", None))["data"] is None
    assert rows.event_dict((8, 1, 3.0, "progress", '{"done": 3}'))["data"] == {"done": 3}
