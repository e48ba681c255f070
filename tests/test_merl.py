"""Tests of gonio.reconstruction.merl: the MERL .binary reader and writer."""

from __future__ import annotations

import os
import pickle
import time
from pathlib import Path

import numpy as np
import pytest

from gonio.reconstruction import merl
from gonio.reconstruction.grid import CHANNEL_SCALE, GRID_SHAPE, N_CELLS, TABLE_SHAPE
from gonio.reconstruction.merl import FILE_BYTES, MerlFormatError, read_merl, write_merl

N_VALUES = 3 * N_CELLS
HEADER = np.array([90, 90, 180], dtype="<i4").tobytes()


def raw_file(path: Path, values=None, header=HEADER, extra=b"") -> Path:
    """Write a file byte by byte, independently of write_merl."""
    if values is None:
        values = np.zeros(N_VALUES)
    with open(path, "wb") as f:
        f.write(header)
        f.write(np.asarray(values, dtype="<f8").tobytes())
        f.write(extra)
    return path


def stored_values(path) -> np.ndarray:
    return np.fromfile(path, dtype="<f8", offset=12)


def flat_position(channel, i, j, k):
    """Position of a value after the header, from the format description."""
    return channel * N_CELLS + k + 180 * (j + 90 * i)


# --------------------------------------------------------------------- layout


def test_constants_match_the_format():
    assert FILE_BYTES == 34_992_012
    assert merl.HEADER_BYTES == 12


def test_read_puts_every_stored_value_in_its_cell(tmp_path):
    # Every stored value is its own file position, so any layout mistake
    # (channel order, axis order, transposition) shows up as a wrong number.
    path = raw_file(tmp_path / "arange.binary", np.arange(N_VALUES, dtype=float))
    table = read_merl(path)
    assert table.shape == TABLE_SHAPE
    assert table.dtype == np.float64
    assert table.flags.c_contiguous and table.flags.writeable
    i, j, k = np.indices(GRID_SHAPE)
    for c in range(3):
        expected = flat_position(c, i, j, k) * CHANNEL_SCALE[c]
        np.testing.assert_array_equal(table[..., c], expected)


def test_read_spot_value_by_hand(tmp_path):
    values = np.zeros(N_VALUES)
    values[flat_position(1, 1, 2, 3)] = 1500.0  # green, cell (1, 2, 3)
    values[flat_position(2, 89, 89, 179)] = -1.0  # blue, last cell: missing
    table = read_merl(raw_file(tmp_path / "spot.binary", values))
    assert table[1, 2, 3, 1] == pytest.approx(1.15)
    assert table[89, 89, 179, 2] == pytest.approx(-1.66 / 1500)
    assert np.count_nonzero(table) == 2


def test_write_puts_each_cell_at_its_file_position(tmp_path):
    table = np.zeros(TABLE_SHAPE)
    table[4, 5, 6, 0] = 2.0
    table[7, 8, 9, 2] = -1.0
    path = tmp_path / "w.binary"
    write_merl(path, table)
    raw = path.read_bytes()
    assert len(raw) == FILE_BYTES
    assert raw[:12] == HEADER
    values = np.frombuffer(raw, dtype="<f8", offset=12)
    assert values[flat_position(0, 4, 5, 6)] == pytest.approx(2.0 * 1500)
    assert values[flat_position(2, 7, 8, 9)] == pytest.approx(-1500 / 1.66)
    assert np.count_nonzero(values) == 2


# ----------------------------------------------------------------- round trip


def header_bytes(path) -> bytes:
    with open(path, "rb") as f:
        return f.read(12)


def test_round_trip_of_a_generated_file(merl_file, merl_table, tmp_path):
    src = merl_file("dark-red-paint")
    table = merl_table("dark-red-paint")  # read_merl(src), cached for the session
    out = tmp_path / "copy.binary"
    write_merl(out, table)
    assert out.stat().st_size == src.stat().st_size == FILE_BYTES
    assert header_bytes(out) == header_bytes(src) == HEADER
    a, b = stored_values(src), stored_values(out)
    np.testing.assert_allclose(b, a, rtol=1e-12, atol=0)


def test_generated_file_reads_as_stored_times_scale(merl_file, merl_table):
    src = merl_file("dark-red-paint")
    table = merl_table("dark-red-paint")
    raw = stored_values(src)
    for c, i, j, k in [(0, 0, 0, 0), (1, 10, 20, 30), (2, 45, 60, 90), (0, 89, 89, 179)]:
        assert table[i, j, k, c] == raw[flat_position(c, i, j, k)] * CHANNEL_SCALE[c]
    # The tool marks below-horizon cells -1 in every channel; they stay negative.
    missing = np.all(table < 0, axis=-1)
    assert np.count_nonzero(~missing) == 1_111_432
    np.testing.assert_allclose(table[missing], -CHANNEL_SCALE[None, :].repeat(missing.sum(), 0))
    assert np.all(table[~missing] >= 0)


def test_round_trip_of_a_synthetic_random_table(tmp_path):
    rng = np.random.default_rng(1)
    # Spread over many magnitudes, negatives included, as a reconstruction may be.
    table = rng.standard_normal(TABLE_SHAPE) * 10.0 ** rng.uniform(-6, 3, TABLE_SHAPE)
    path = tmp_path / "random.binary"
    write_merl(path, table)
    back = read_merl(path)
    np.testing.assert_allclose(back, table, rtol=1e-12, atol=0)
    assert header_bytes(path) == HEADER


def test_str_and_path_are_accepted(tmp_path):
    # (every other test writes through a pathlib.Path)
    path = str(tmp_path / "t.binary")
    write_merl(path, np.full(TABLE_SHAPE, 0.25))
    np.testing.assert_allclose(read_merl(path), 0.25, rtol=1e-12)
    np.testing.assert_allclose(read_merl(Path(path)), 0.25, rtol=1e-12)


def test_write_replaces_an_existing_file(tmp_path):
    path = tmp_path / "t.binary"
    write_merl(path, np.full(TABLE_SHAPE, 1.0))
    write_merl(path, np.full(TABLE_SHAPE, 2.0))
    np.testing.assert_allclose(read_merl(path), 2.0, rtol=1e-12)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.binary"]


def test_written_file_has_ordinary_permissions(tmp_path):
    # A temp-file-and-rename writer easily leaves tables readable by the
    # owner only (mkstemp's 0600); the file must follow the umask instead.
    mask = os.umask(0o022)
    try:
        path = tmp_path / "t.binary"
        write_merl(path, np.zeros(TABLE_SHAPE))
    finally:
        os.umask(mask)
    assert path.stat().st_mode & 0o777 == 0o644


def test_read_is_fast(tmp_path):
    # The target is < 0.3 s; the bound here is loose so a loaded CI machine
    # does not fail, while a per-value Python loop (many seconds) still would.
    path = raw_file(tmp_path / "t.binary")
    read_merl(path)  # warm the page cache
    start = time.perf_counter()
    read_merl(path)
    assert time.perf_counter() - start < 1.5


# ------------------------------------------------------------------ bad files


def assert_format_error(path, *fragments):
    with pytest.raises(MerlFormatError) as info:
        read_merl(path)
    message = str(info.value)
    assert os.fspath(path) in message
    assert info.value.path == os.fspath(path)
    for fragment in fragments:
        assert fragment in message, f"{fragment!r} not in {message!r}"
    return message


def test_error_type_is_a_picklable_value_error():
    assert issubclass(MerlFormatError, ValueError)
    err = pickle.loads(pickle.dumps(MerlFormatError("/x/y.binary", "file too short")))
    assert isinstance(err, MerlFormatError)
    assert str(err) == "/x/y.binary: file too short"
    assert err.problem == "file too short"


def test_missing_file(tmp_path):
    assert_format_error(tmp_path / "nothing-here.binary", "no such file")


def test_missing_folder_in_path(tmp_path):
    (tmp_path / "plain").write_bytes(b"")
    assert_format_error(tmp_path / "plain" / "x.binary", "no such file")


def test_directory(tmp_path):
    folder = tmp_path / "folder.binary"
    folder.mkdir()
    assert_format_error(folder, "is a directory")


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs os.mkfifo")
def test_not_a_regular_file(tmp_path):
    fifo = tmp_path / "pipe.binary"
    os.mkfifo(fifo)
    assert_format_error(fifo, "not a regular file")


@pytest.mark.parametrize("size", [0, 5, 11])
def test_shorter_than_the_header(tmp_path, size):
    path = tmp_path / "stub.binary"
    path.write_bytes(HEADER[:size])
    assert_format_error(path, "file too short", f"{size} bytes", "header")


@pytest.mark.parametrize("n_values", [0, 1, N_VALUES // 2, N_VALUES - 1])
def test_truncated_after_the_header(tmp_path, n_values):
    path = raw_file(tmp_path / "cut.binary", np.zeros(n_values))
    assert_format_error(path, "file too short", f"{12 + 8 * n_values:,} bytes", "34,992,012")


def test_half_a_value_missing(tmp_path):
    path = tmp_path / "odd.binary"
    path.write_bytes(HEADER + bytes(8 * N_VALUES - 3))
    assert_format_error(path, "file too short", "34,992,009 bytes")


@pytest.mark.parametrize("extra", [b"\x00", bytes(8)])
def test_too_long(tmp_path, extra):
    path = raw_file(tmp_path / "long.binary", extra=extra)
    assert_format_error(path, "file too long", f"{FILE_BYTES + len(extra):,} bytes", "34,992,012")


@pytest.mark.parametrize(
    "dims",
    [(90, 90, 360), (180, 90, 90), (0, 0, 0), (-1, 90, 180), (90, 90, 181)],
)
def test_wrong_header_dimensions(tmp_path, dims):
    # The header is checked first, so a short body is enough (and keeps the
    # test fast); the big-endian case below uses a full-size file.
    path = raw_file(
        tmp_path / "dims.binary", np.zeros(100), header=np.array(dims, dtype="<i4").tobytes()
    )
    message = assert_format_error(path, "header", "{} {} {}".format(*dims), "90 90 180")
    assert "big-endian" not in message


def test_header_checked_before_the_size(tmp_path):
    # A short file with a foreign header is reported for its header: that is
    # what explains the size.
    path = tmp_path / "small.binary"
    path.write_bytes(np.array([1, 2, 3], dtype="<i4").tobytes() + bytes(48))
    assert_format_error(path, "header", "1 2 3", "90 90 180")


def test_big_endian_header_is_recognised(tmp_path):
    path = raw_file(tmp_path / "be.binary", header=np.array([90, 90, 180], dtype=">i4").tobytes())
    assert_format_error(path, "header", "big-endian", "90 90 180")


def test_non_finite_values(tmp_path):
    values = np.zeros(N_VALUES)
    first = flat_position(1, 1, 2, 5)  # green channel, cell (1, 2, 5)
    values[first] = np.inf
    values[flat_position(2, 80, 3, 7)] = np.nan
    values[flat_position(2, 80, 3, 8)] = -np.inf
    path = raw_file(tmp_path / "nan.binary", values)
    assert_format_error(
        path,
        "3 NaN or infinite values",
        f"value index {first}",
        "green",
        "theta_h=1, theta_d=2, phi_d=5",
    )


# -------------------------------------------------------------- bad writes


@pytest.mark.parametrize(
    "shape",
    [(90, 90, 180), (90, 90, 90, 3), (3, 90, 90, 180), (90, 90, 180, 1), (90 * 90 * 180, 3)],
)
def test_write_rejects_wrong_shape(tmp_path, shape):
    path = tmp_path / "shape.binary"
    with pytest.raises(MerlFormatError) as info:
        write_merl(path, np.zeros(shape))
    message = str(info.value)
    assert str(path) in message and "shape" in message and str(shape) in message
    assert not path.exists()
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_write_rejects_non_finite(tmp_path, bad):
    table = np.zeros(TABLE_SHAPE)
    table[3, 4, 5, 2] = bad
    table[60, 0, 0, 0] = bad
    path = tmp_path / "nan.binary"
    with pytest.raises(MerlFormatError) as info:
        write_merl(path, table)
    message = str(info.value)
    assert str(path) in message
    assert "2 NaN or infinite values" in message
    assert "theta_h=3, theta_d=4, phi_d=5, blue" in message
    assert list(tmp_path.iterdir()) == []


def test_write_rejects_values_that_overflow_when_scaled(tmp_path):
    table = np.zeros(TABLE_SHAPE)
    table[0, 0, 1, 0] = 1e307  # times 1500 is beyond float64
    with pytest.raises(MerlFormatError, match="too large"):
        write_merl(tmp_path / "big.binary", table)


@pytest.mark.parametrize("dtype", [complex, object, str])
def test_write_rejects_non_real_tables(tmp_path, dtype):
    with pytest.raises(MerlFormatError, match="real numbers"):
        write_merl(tmp_path / "c.binary", np.zeros(TABLE_SHAPE[:1], dtype=dtype))


def test_write_accepts_float32(tmp_path):
    path = tmp_path / "f32.binary"
    write_merl(path, np.ones(TABLE_SHAPE, dtype=np.float32))
    np.testing.assert_allclose(read_merl(path), 1.0, rtol=1e-12)


@pytest.fixture
def existing(tmp_path):
    path = tmp_path / "keep.binary"
    write_merl(path, np.full(TABLE_SHAPE, 0.5))
    return path, path.read_bytes()


def test_rejected_write_leaves_existing_file_intact(existing):
    path, before = existing
    table = np.ones(TABLE_SHAPE)
    table[1, 1, 1, 1] = np.nan
    with pytest.raises(MerlFormatError):
        write_merl(path, table)
    assert path.read_bytes() == before


@pytest.mark.parametrize("fail_at", ["fsync", "replace"])
def test_crash_during_write_leaves_existing_file_intact(existing, monkeypatch, fail_at):
    # Simulate a failure after the data was (partly) written: the disk fills
    # at the flush, or the rename fails.  The old table must survive whole and
    # the temporary file must not be left behind.
    path, before = existing

    def boom(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(merl.os, fail_at, boom)
    with pytest.raises(OSError, match="No space left"):
        write_merl(path, np.full(TABLE_SHAPE, 3.0))
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert [p.name for p in path.parent.iterdir()] == [path.name]


def test_interrupt_during_write_cleans_up(existing, monkeypatch):
    path, before = existing
    real_fsync = os.fsync

    def interrupted(fd):
        # the whole table has been handed to the OS at this point
        assert os.fstat(fd).st_size == FILE_BYTES
        raise KeyboardInterrupt

    monkeypatch.setattr(merl.os, "fsync", interrupted)
    with pytest.raises(KeyboardInterrupt):
        write_merl(path, np.full(TABLE_SHAPE, 3.0))
    monkeypatch.setattr(merl.os, "fsync", real_fsync)
    assert path.read_bytes() == before
    assert [p.name for p in path.parent.iterdir()] == [path.name]


def test_write_into_missing_folder_fails_cleanly(tmp_path):
    with pytest.raises(FileNotFoundError):
        write_merl(tmp_path / "no" / "t.binary", np.zeros(TABLE_SHAPE))


def test_write_over_a_directory_fails(tmp_path):
    folder = tmp_path / "d.binary"
    folder.mkdir()
    with pytest.raises(IsADirectoryError):
        write_merl(folder, np.zeros(TABLE_SHAPE))
    assert folder.is_dir()
    assert [p.name for p in tmp_path.iterdir()] == ["d.binary"]
