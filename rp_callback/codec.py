"""Compact bytes for a window's observations in the queue: image windows compressed, everything else ``.npy``.

A window of 10 uint8 frames of 84x84x4 is 280 KB raw, and its next observations as many again. ``encode``
splits an image window into its 2-D planes (one per channel per step), keeps each distinct plane once and
deflates them (zlib); a plane already in ``reference`` (the window's observations, for its next
observations: a step's next observation is the following step's observation) is stored as an index into it.
Stacked frames (``VecFrameStack``) repeat planes from one step to the next, so they are kept once too.
``decode`` gives the array back exactly, and reads plain ``.npy`` bytes as well, so a queue holding both
reads both.

Layout of an encoded array: ``MAGIC``, a 4-byte little-endian header length, a JSON header (dtype, shape,
whether the planes are a channel-last image's, how many planes ``reference`` had and each plane's index)
and the deflated distinct planes.
"""

from __future__ import annotations

import functools
import io
import json
import math
import re
import struct
import zlib
from typing import Any

import numpy as np

from rp_callback.window import image_observations

MAGIC = b"RPZ1"
NPY_MAGIC = b"\x93NUMPY"
LEVEL = 6  # zlib's default: level 9 saves about 1% more on image windows and takes twice as long


def compressible(x: np.ndarray) -> bool:
    """Whether ``encode`` pays for this array: a window (W, ...) of uint8 images (``image_observations``)."""
    return image_observations(np.asarray(x), 1)


def encode(x: np.ndarray, reference: np.ndarray | None = None) -> bytes:
    """An array as compressed bytes that ``decode`` turns back into it exactly (dtype, shape, values).

    Args:
        x: (W, ...) a window's observations; any dtype and shape is taken, image windows pay.
        reference: an array of x's dtype and step shape whose planes may be stored as indices (the window's
            observations, when ``x`` is its next observations); ``decode`` needs the same one.
    """
    x = _contiguous(x)
    if x.dtype.hasobject or x.dtype.fields is not None:
        raise TypeError(f"encode takes plain numeric arrays, got dtype {x.dtype}")
    planes, channels_last = _planes(x)
    table: dict[bytes, int] = {}
    n_ref = 0
    if reference is not None:
        ref = _contiguous(reference)
        if ref.dtype != x.dtype or ref.shape[1:] != x.shape[1:]:
            raise ValueError(
                f"reference must have x's dtype and step shape: got {ref.dtype} {ref.shape[1:]}, "
                f"x is {x.dtype} {x.shape[1:]}"
            )
        ref_planes, _ = _planes(ref)
        n_ref = len(ref_planes)
        for i, plane in enumerate(ref_planes):
            table.setdefault(plane.tobytes(), i)
    index: list[int] = []
    kept: list[bytes] = []
    for plane in planes:
        key = plane.tobytes()
        if key not in table:
            table[key] = n_ref + len(kept)
            kept.append(key)
        index.append(table[key])
    header = {
        "dtype": x.dtype.str,
        "shape": list(x.shape),
        "channels_last": channels_last,
        "reference": n_ref,
        "index": index,
    }
    head = json.dumps(header, separators=(",", ":")).encode()
    return MAGIC + struct.pack("<I", len(head)) + head + zlib.compress(b"".join(kept), LEVEL)


def decode(b: bytes, reference: np.ndarray | None = None) -> np.ndarray:
    """``encode``'s bytes (or plain ``.npy`` bytes) back to the array; object arrays are refused.

    ``reference``: the array ``encode`` was given as its reference, where it was given one.
    """
    if not b.startswith(MAGIC):
        if not b.startswith(NPY_MAGIC):
            raise ValueError("not an encoded array: neither this codec's bytes nor .npy")
        return read_npy(b)
    (n_head,) = struct.unpack_from("<I", b, len(MAGIC))
    start = len(MAGIC) + 4
    header: dict[str, Any] = json.loads(b[start : start + n_head])
    dtype, shape = np.dtype(header["dtype"]), tuple(header["shape"])
    out = np.empty(shape, dtype=dtype)
    planes, _ = _planes(out, header["channels_last"])
    n_ref = int(header["reference"])
    ref_planes = None
    if n_ref:
        if reference is None:
            raise ValueError("this array was encoded against a reference (the window's obs): pass it")
        ref_planes, _ = _planes(_contiguous(reference), header["channels_last"])
        if len(ref_planes) != n_ref or ref_planes.shape[1:] != planes.shape[1:]:
            raise ValueError("the reference given is not the one this array was encoded against")
    size = planes.shape[1] * dtype.itemsize
    data = zlib.decompress(b[start + n_head :])
    for i, j in enumerate(header["index"]):
        if j < n_ref:
            assert ref_planes is not None
            planes[i] = ref_planes[j]
        else:
            k = j - n_ref
            planes[i] = np.frombuffer(data, dtype=dtype, count=planes.shape[1], offset=k * size)
    if header["channels_last"]:
        out[...] = np.moveaxis(planes.reshape(shape[0], shape[-1], *shape[1:-1]), 1, -1)
    return out


def _contiguous(x: np.ndarray) -> np.ndarray:
    """x as a C-contiguous array of its own shape (``np.ascontiguousarray`` makes a 0-d array 1-d)."""
    x = np.asarray(x)
    return x if x.flags.c_contiguous else x.copy(order="C")


def _planes(x: np.ndarray, channels_last: bool | None = None) -> tuple[np.ndarray, bool]:
    """(n, plane_size) the 2-D planes of a window (W, ...), one per channel per step, and whether its steps
    are channel-last images (SB3's rule: channel first when the first axis is the smallest).

    A channel-first window's planes are a view of it (``decode`` fills them in place); a channel-last
    window's are a copy with the channels moved in front. Steps of other shapes are one plane each.
    """
    if x.ndim == 0:
        return x.reshape(1, 1), False
    n, step = x.shape[0], x.shape[1:]
    if channels_last is None:
        channels_last = len(step) == 3 and int(np.argmin(step)) != 0
    if len(step) == 3 and channels_last:
        moved = np.ascontiguousarray(np.moveaxis(x, -1, 1))
        return moved.reshape(n * step[2], step[0] * step[1]), True
    if len(step) == 3:
        return x.reshape(n * step[0], step[1] * step[2]), False
    return x.reshape(n, int(np.prod(step, dtype=np.int64))), False


# np.save's header of a plain array: a dict literal, padded with spaces to a 64-byte boundary and a newline
_NPY_HEADER = re.compile(
    rb"\{'descr': '([^']+)', 'fortran_order': (True|False), 'shape': \(([0-9, ]*)\), \} *\n?"
)


def read_npy(b: bytes) -> np.ndarray:
    """``.npy`` bytes back to an array, as ``np.load(..., allow_pickle=False)`` reads them (a writable copy;
    object arrays refused), without ``np.load``'s ``ast.literal_eval`` of the header for plain arrays.

    The queue reads windows in the web server's threads at once, and on CPython 3.11 before 3.11.8 two threads
    parsing Python at the same moment can make one of them fail with a spurious ``SystemError`` ("AST
    constructor recursion depth mismatch", CPython issue 106905). The header of a plain array (one dtype
    string, C or Fortran order, a shape) is read here directly, once per distinct header; any other
    (structured dtypes) goes to ``np.load``.
    """
    if not b.startswith(NPY_MAGIC) or len(b) < 10:
        raise ValueError("not .npy bytes: the magic string is missing")
    major = b[6]
    start = 10 if major == 1 else 12
    if major not in (1, 2, 3) or len(b) < start:
        return np.load(io.BytesIO(b), allow_pickle=False)
    (n_head,) = struct.unpack_from("<H" if major == 1 else "<I", b, 8)
    parsed = _npy_header(b[start : start + n_head])
    if parsed is None:
        return np.load(io.BytesIO(b), allow_pickle=False)
    dtype, fortran, shape = parsed
    count = math.prod(shape)
    data = memoryview(b)[start + n_head :]
    if len(data) < count * dtype.itemsize:
        raise ValueError(f"EOF: reading array data, expected {count * dtype.itemsize} bytes got {len(data)}")
    flat = np.frombuffer(data, dtype=dtype, count=count).copy()
    return flat.reshape(shape[::-1]).transpose() if fortran else flat.reshape(shape)


@functools.lru_cache(maxsize=256)
def _npy_header(head: bytes) -> tuple[np.dtype, bool, tuple[int, ...]] | None:
    """A plain array's (dtype, fortran order, shape) from its ``.npy`` header; None for any other header."""
    m = _NPY_HEADER.fullmatch(head)
    if m is None:
        return None
    dims = [d.strip() for d in m.group(3).decode().split(",")]
    if any(d and not d.isdigit() for d in dims):
        return None
    dtype = np.dtype(m.group(1).decode())
    if dtype.hasobject:
        raise ValueError("Object arrays cannot be loaded when allow_pickle=False")
    if dtype.fields is not None or dtype.subdtype is not None:
        return None
    return dtype, m.group(2) == b"True", tuple(int(d) for d in dims if d)
