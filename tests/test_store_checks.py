"""The store's argument checks: each returns the value as stored, or raises InvalidInput naming the argument."""

from __future__ import annotations

import enum
import math

import numpy as np
import pytest

from gonio.acquisition.store import InvalidInput, checks


def test_finite():
    assert checks.finite(3, "x") == 3.0 and type(checks.finite(np.float32(0.5), "x")) is float
    assert checks.finite(0, "x", minimum=0) == 0.0
    for value, message in ((True, "x must be a number, got bool True"), ("1", "must be a number"),
                           (math.nan, "finite"), (-math.inf, "finite"), (None, "NoneType")):
        with pytest.raises(InvalidInput, match=message):
            checks.finite(value, "x")
    with pytest.raises(InvalidInput, match="x must be > 0, got 0.0"):
        checks.finite(0, "x", positive=True)
    with pytest.raises(InvalidInput, match="x must be >= 1, got 0.5"):
        checks.finite(0.5, "x", minimum=1)


def test_integer_and_row_id():
    assert checks.integer(np.int64(7), "n") == 7 and type(checks.integer(np.int64(7), "n")) is int
    for value in (True, np.bool_(False), 1.0, "1", None):
        with pytest.raises(InvalidInput, match="n must be an integer"):
            checks.integer(value, "n")
    with pytest.raises(InvalidInput, match="n must be an integer >= 0, got -1"):
        checks.integer(-1, "n", minimum=0)
    with pytest.raises(InvalidInput, match=r"too large \(at most 2\*\*63 - 1\)"):
        checks.integer(2 ** 63, "n")
    assert checks.row_id(1, "run id") == 1
    with pytest.raises(InvalidInput, match="run id must be an integer >= 1, got 0"):
        checks.row_id(0, "run id")


def test_vector():
    assert checks.vector(np.array([1, 2, 3]), "counts", 3) == [1.0, 2.0, 3.0]
    with pytest.raises(InvalidInput, match=r"counts must be 3 numbers, got 2: \[1, 2\]"):
        checks.vector((1, 2), "counts", 3)
    with pytest.raises(InvalidInput, match="counts must be 3 numbers, got int 5"):
        checks.vector(5, "counts", 3)
    with pytest.raises(InvalidInput, match=r"counts\[1\] must be a finite number"):
        checks.vector((1, math.nan, 3), "counts", 3)


def test_text_and_json_text():
    assert checks.text("x", "device") == "x" and checks.text(None, "reason", optional=True) is None
    assert checks.text("", "reason", optional=True) == ""
    with pytest.raises(InvalidInput, match="device must be a non-empty string, got '  '"):
        checks.text("  ", "device")
    with pytest.raises(InvalidInput, match="reason must be a string or None, got 3"):
        checks.text(3, "reason", optional=True)
    assert checks.json_text({"b": 1, "a": [1.5, None]}, "options") == '{"a": [1.5, null], "b": 1}'
    assert checks.json_text(None, "data") == "null"
    with pytest.raises(InvalidInput, match="options must be a JSON object"):
        checks.json_text([1], "options", require_object=True)
    with pytest.raises(InvalidInput, match="without NaN/inf"):
        checks.json_text({"x": math.inf}, "data")
    with pytest.raises(InvalidInput, match="JSON-serialisable"):
        checks.json_text({"x": object()}, "data")


def test_page():
    assert checks.page(0, 1) == (0, 1) and checks.page(5, 100_000) == (5, 100_000)
    with pytest.raises(InvalidInput, match="limit must be at most 100000, got 100001"):
        checks.page(0, 100_001)
    with pytest.raises(InvalidInput, match="after"):
        checks.page(-1, 10)
    with pytest.raises(InvalidInput, match="limit"):
        checks.page(0, 0)


def test_reading_values_in_column_order():
    class Flags(enum.IntFlag):
        A = 1
        B = 4

    row = checks.reading_values(np.int64(5), 17, [1, 2, 3, 4], (10, 20, 30), 1, 1e6, 10, 2, Flags.A | Flags.B, 1.5)
    assert row == (5, 17, 1.0, 2.0, 3.0, 4.0, 10.0, 20.0, 30.0, 1.0, 1e6, 10.0, 2, 5, 1.5, None, None, None,
                   None, None, None)
    assert type(row[13]) is int
    row = checks.reading_values(5, 17, [1, 2, 3, 4], (10, 20, 30), 1, 1e6, 10, 2, 0, 1.5, (0.1, 0.2, 0.3))
    assert row[-6:] == (0.1, 0.2, 0.3, None, None, None)
    row = checks.reading_values(5, 17, [1, 2, 3, 4], (10, 20, 30), 1, 1e6, 10, 2, 0, 1.5, (0.1, -0.002, 0.3),
                                (0.01, 0.004, np.float32(0)))
    assert row[-6:] == (0.1, -0.002, 0.3, 0.01, 0.004, 0.0)
    for sigma, message in (((0.1, -0.01, 0.2), r"sigma\[1\] must be a standard deviation >= 0, got -0.01"),
                           ((0.1, math.nan, 0.2), r"sigma\[1\] must be a finite number, got nan"),
                           ((0.1, 0.2), "sigma must be 3 numbers, got 2")):
        with pytest.raises(InvalidInput, match=message):
            checks.reading_values(5, 17, [1, 2, 3, 4], (10, 20, 30), 1, 1e6, 10, 2, 0, 1.5, (0.1, 0.2, 0.3), sigma)
    with pytest.raises(InvalidInput, match="give it only with a reflectance"):
        checks.reading_values(5, 17, [1, 2, 3, 4], (10, 20, 30), 1, 1e6, 10, 2, 0, 1.5, None, (0.1, 0.1, 0.1))
    with pytest.raises(InvalidInput, match="full_well must be > 0"):
        checks.reading_values(5, 17, [1, 2, 3, 4], (10, 20, 30), 1, 0, 10, 2, 0, 1.5)
