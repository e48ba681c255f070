"""Mitsuba's tensor container (``tensor_file``): named n-dimensional arrays in one binary file.

The container of the RGL ``.bsdf`` materials (Dupuy & Jakob 2018) that
Mitsuba 3's ``measured`` plugin reads (``src/core/tensor.cpp``).  Layout,
little-endian throughout:

* 12 bytes ``b"tensor_file\\0"``, then the version as two bytes ``1, 0``, then
  the number of fields as ``uint32``;
* per field: name length ``uint16``, the UTF-8 name, number of dimensions
  ``uint16``, the type code ``uint8`` (Mitsuba's ``Struct.Type``: 1 uint8,
  2 int8, 3 uint16, 4 int16, 5 uint32, 6 int32, 7 uint64, 8 int64, 9 float16,
  10 float32, 11 float64), the byte offset of its data ``uint64``, and its
  shape as ``uint64`` per dimension;
* the data of each field, C order, at its offset (here aligned to 8 bytes).

:func:`write_tensor_file` and :func:`read_tensor_file` are our own numpy
code; every problem with a file is a :class:`TensorFileError` naming the
file and what is wrong, never a bare ``struct.error`` or a numpy reshape
error.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from ..errors import GonioError
from ..files import write_atomic

__all__ = ["TensorFileError", "MAGIC", "write_tensor_file", "read_tensor_file"]

#: The first 14 bytes of every tensor file: the identifier and version 1.0.
MAGIC = b"tensor_file\0"
VERSION = (1, 0)

_CODE_OF_DTYPE = {
    np.dtype("uint8"): 1, np.dtype("int8"): 2, np.dtype("<u2"): 3, np.dtype("<i2"): 4,
    np.dtype("<u4"): 5, np.dtype("<i4"): 6, np.dtype("<u8"): 7, np.dtype("<i8"): 8,
    np.dtype("<f2"): 9, np.dtype("<f4"): 10, np.dtype("<f8"): 11,
}
_DTYPE_OF_CODE = {code: dtype for dtype, code in _CODE_OF_DTYPE.items()}
_ALIGN = 8
#: More fields or dimensions than this is a garbled header, not a material.
_MAX_FIELDS = 1024
_MAX_NDIM = 16


class TensorFileError(GonioError, ValueError):
    """A file is not a readable Mitsuba tensor file; the message names the file and the fault."""

    def __init__(self, path, problem):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}")


def write_tensor_file(path, fields: dict) -> None:
    """Write named arrays (or ``str``, stored as ``uint8`` UTF-8) as a tensor file, atomically.

    Parameters
    ----------
    path : str or os.PathLike
    fields : dict of str to array_like or str
        Written in the dict's order; dtypes must be one of the container's
        eleven (bool is not one: give uint8).
    """
    arrays = {}
    for name, value in fields.items():
        if isinstance(value, str):
            value = np.frombuffer(value.encode("utf-8"), dtype=np.uint8)
        array = np.ascontiguousarray(value)
        dtype = array.dtype.newbyteorder("<") if array.dtype.byteorder == ">" else array.dtype
        if dtype not in _CODE_OF_DTYPE:
            raise TensorFileError(path, f"field {name!r} has dtype {array.dtype}, which a tensor file cannot hold")
        arrays[name] = array.astype(dtype, copy=False)

    header_size = len(MAGIC) + 2 + 4
    for name, array in arrays.items():
        header_size += 2 + len(name.encode("utf-8")) + 2 + 1 + 8 + 8 * array.ndim
    offset = -(-header_size // _ALIGN) * _ALIGN
    header = [MAGIC, struct.pack("<BBI", *VERSION, len(arrays))]
    body = []
    for name, array in arrays.items():
        label = name.encode("utf-8")
        header.append(struct.pack("<H", len(label)) + label)
        header.append(struct.pack("<HBQ", array.ndim, _CODE_OF_DTYPE[array.dtype], offset))
        header.append(struct.pack(f"<{array.ndim}Q", *array.shape))
        data = array.tobytes()
        padding = -len(data) % _ALIGN
        body.append(data + b"\0" * padding)
        offset += len(data) + padding
    head = b"".join(header)
    head += b"\0" * (-len(head) % _ALIGN)

    def write(f):
        f.write(head)
        for chunk in body:
            f.write(chunk)

    write_atomic(path, write)


def read_tensor_file(path) -> dict[str, np.ndarray]:
    """The named arrays of a tensor file (read-only views of its bytes).

    Raises
    ------
    TensorFileError
        The file is missing, not a tensor file, of another version, or its
        field table is truncated or points outside the file.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except IsADirectoryError:
        raise TensorFileError(path, "is a folder, not a tensor file") from None
    except OSError as error:
        raise TensorFileError(path, f"cannot be read ({error.strerror or error})") from None
    if len(data) < len(MAGIC) + 6:
        raise TensorFileError(path, f"is {len(data)} bytes, too short for a tensor file (truncated?)")
    if data[: len(MAGIC)] != MAGIC:
        raise TensorFileError(path, "is not a Mitsuba tensor file (it does not start with 'tensor_file')")
    major, minor, count = struct.unpack_from("<BBI", data, len(MAGIC))
    if (major, minor) != VERSION:
        raise TensorFileError(path, f"is tensor file version {major}.{minor}; only {VERSION[0]}.{VERSION[1]} is known")
    if count > _MAX_FIELDS:
        raise TensorFileError(path, f"claims {count} fields, more than {_MAX_FIELDS}: the header is garbled")
    position = len(MAGIC) + 6
    fields = {}
    try:
        for _ in range(count):
            (length,) = struct.unpack_from("<H", data, position)
            position += 2
            name = data[position:position + length].decode("utf-8")
            if len(name.encode("utf-8")) != length:
                raise struct.error("name cut short")
            position += length
            ndim, code, offset = struct.unpack_from("<HBQ", data, position)
            position += 11
            if ndim > _MAX_NDIM:
                raise TensorFileError(path, f"field {name!r} claims {ndim} dimensions: the header is garbled")
            shape = struct.unpack_from(f"<{ndim}Q", data, position)
            position += 8 * ndim
            if code not in _DTYPE_OF_CODE:
                raise TensorFileError(path, f"field {name!r} has unknown type code {code}")
            dtype = _DTYPE_OF_CODE[code]
            n_bytes = int(np.prod(shape, dtype=object)) * dtype.itemsize
            if offset + n_bytes > len(data):
                raise TensorFileError(
                    path, f"field {name!r} needs bytes {offset}..{offset + n_bytes} but the file has "
                    f"{len(data)} (truncated?)"
                )
            values = np.frombuffer(data, dtype=dtype, count=n_bytes // dtype.itemsize, offset=offset)
            fields[name] = values.reshape(shape)
    except (struct.error, UnicodeDecodeError):
        raise TensorFileError(
            path, f"the field table is cut short or garbled (at byte {position} of {len(data)})"
        ) from None
    return fields

