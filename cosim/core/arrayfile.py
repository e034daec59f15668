"""Named numpy arrays in one flat file, read back through a memory map.

A perception-cache entry holds some 60 arrays of one frame. As an ``.npz`` archive,
reading it parses a zip member and an ``.npy`` header per array (~20 ms a frame,
``benchmarks/bench_run.py``). Here the file is a fixed head (magic, format, table
length), a JSON table (each array's name, dtype, shape and byte offset), then each
array's bytes at a 64-byte aligned offset. Reading maps the file copy-on-write and
makes every array a view into the map: no parsing per array and no copy; an array
written to changes the reader's pages, never the file.

Written atomically (:func:`cosim.core.files.replacing`). A file that is not one of
these, or is cut short, raises ``ValueError``.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np

from cosim.core.files import replacing

MAGIC = b"COSIMARR"
FORMAT = 1
_HEAD = struct.Struct("<8sII")  # magic, format, table length in bytes
_ALIGN = 64


def _aligned(n: int) -> int:
    return -(-n // _ALIGN) * _ALIGN


def write_arrays(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """``arrays`` (name -> array of any fixed-size dtype) -> the file ``path``."""
    table, blocks, offset = [], [], 0
    for name, value in arrays.items():
        a = np.asarray(value)
        a = a if a.flags.c_contiguous else a.copy(order="C")  # (ascontiguousarray makes 0-d 1-d)
        if a.dtype.hasobject:
            raise ValueError(f"array {name!r}: dtype {a.dtype} holds Python objects")
        table.append({"name": name, "dtype": a.dtype.str, "shape": list(a.shape), "offset": offset})
        blocks.append(a)
        offset += _aligned(a.nbytes)
    header = json.dumps(table, separators=(",", ":")).encode()
    start = _aligned(_HEAD.size + len(header))
    with replacing(Path(path)) as tmp, open(tmp, "wb") as f:
        f.write(_HEAD.pack(MAGIC, FORMAT, len(header)) + header)
        f.write(bytes(start - _HEAD.size - len(header)))
        for a in blocks:
            f.write(memoryview(a.reshape(-1).view(np.uint8)))
            f.write(bytes(_aligned(a.nbytes) - a.nbytes))


def read_arrays(path: Path) -> dict[str, np.ndarray]:
    """The arrays of ``path`` as :func:`write_arrays` stored them, each a view of one map."""
    data = np.memmap(path, dtype=np.uint8, mode="c")
    if len(data) < _HEAD.size:
        raise ValueError(f"{path}: {len(data)} bytes, shorter than an array file's head")
    magic, version, length = _HEAD.unpack(data[:_HEAD.size].tobytes())
    if magic != MAGIC or version != FORMAT:
        raise ValueError(f"{path}: not an array file of format {FORMAT}")
    table = json.loads(data[_HEAD.size:_HEAD.size + length].tobytes())
    start = _aligned(_HEAD.size + length)
    arrays = {}
    for entry in table:
        dtype, shape = np.dtype(entry["dtype"]), tuple(entry["shape"])
        begin = start + int(entry["offset"])
        end = begin + dtype.itemsize * int(np.prod(shape, dtype=np.int64))
        if end > len(data):
            raise ValueError(f"{path}: array {entry['name']!r} runs past the end of the file")
        arrays[entry["name"]] = data[begin:end].view(np.ndarray).view(dtype).reshape(shape)
    return arrays
