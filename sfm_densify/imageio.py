"""Image reading and PNG encoding that is safe in any import order.

The clash, found with ``LD_DEBUG=bindings``: pycolmap 4.2.1's ``_core`` module links a
zlib of its own statically *and exports its symbols*, and it also needs the system
``libz.so.1``. When ``libz.so.1`` is first loaded as pycolmap's dependency, its lookup
scope starts at pycolmap's module, so libz's internal calls (``deflate`` ->
``deflateReset``, ``deflateEnd``, ...) bind to pycolmap's copy, whose stream state
differs: ``zlib.compress`` and ``cv2.imwrite`` of a PNG then abort (``free(): invalid
pointer``). When ``libz.so.1`` is loaded before pycolmap (Python built with zlib,
``import cv2`` or ``import zlib`` first), its scope never contains pycolmap and
everything works. ``sfm_densify/__init__`` imports cv2 and zlib before anything imports
pycolmap, so a process that imports sfm_densify first is safe.

:func:`zlib_is_safe` checks that order in the running process (the dynamic loader's
list of loaded objects, in load order). :func:`encode_png` compresses (zlib level 1,
the PNG "Up" filter) when it is safe, and otherwise writes *stored* (uncompressed)
deflate blocks, which need only the pure checksum functions (``zlib.crc32`` /
``zlib.adler32``); any PNG reader reads both.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path
from typing import Optional

import numpy as np

from .errors import ImageReadError

__all__ = ["ImageReadError", "read_rgb", "encode_png", "decode_png", "decode_stored_png", "zlib_is_safe"]

_SAFE: Optional[bool] = None


def loaded_objects() -> list[str]:
    """Paths of the shared objects in this process, in the dynamic loader's load order."""
    import ctypes

    class _Info(ctypes.Structure):
        _fields_ = [("addr", ctypes.c_void_p), ("name", ctypes.c_char_p)]

    names: list[str] = []
    callback_t = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.POINTER(_Info), ctypes.c_size_t, ctypes.c_void_p)

    def visit(info, size, data):
        names.append((info.contents.name or b"").decode(errors="replace"))
        return 0

    ctypes.CDLL(None).dl_iterate_phdr(callback_t(visit), None)
    return names


def zlib_is_safe() -> bool:
    """True when zlib compression cannot hit the pycolmap clash (module docstring): the
    system ``libz`` was loaded before pycolmap's module, or pycolmap is not loaded. Once
    true it stays true (libz's bindings are fixed when it is loaded); a false answer is
    checked again next time (pycolmap may not have been loaded yet)."""
    global _SAFE
    if _SAFE:
        return True
    try:
        objs = loaded_objects()
    except (OSError, AttributeError):  # no dl_iterate_phdr (not glibc): do not risk it
        return False
    libz = next((i for i, n in enumerate(objs) if "/libz.so" in n), None)
    core = next((i for i, n in enumerate(objs) if "pycolmap" in n and "_core" in n), None)
    if core is None or libz is None:
        # no pycolmap yet, or a Python with zlib built in (no libz to capture): safe now,
        # but not cached, since a later pycolmap import may load libz in its own scope
        return True
    _SAFE = libz < core
    return _SAFE


def read_rgb(path: Path | str) -> np.ndarray:
    """Read an image file as (H, W, 3) uint8 RGB (16-bit images are scaled to 8 bits)."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise ImageReadError(f"{path}: image file not found")
    data = np.fromfile(str(path), dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise ImageReadError(f"{path}: cannot decode the image (corrupt or not an image)")
    if img.dtype == np.uint16:
        img = (img // 257).astype(np.uint8)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    elif img.shape[2] == 4:
        img = img[..., :3]
    return np.ascontiguousarray(img[..., ::-1])


def _stored_deflate(data: bytes) -> bytes:
    """A zlib stream (RFC 1950) holding ``data`` in stored deflate blocks (RFC 1951)."""
    out = [b"\x78\x01"]
    n = len(data)
    for start in range(0, max(n, 1), 65535):
        block = data[start:start + 65535]
        final = 1 if start + 65535 >= n else 0
        out.append(struct.pack("<BHH", final, len(block), len(block) ^ 0xFFFF) + block)
    out.append(struct.pack(">I", zlib.adler32(data) & 0xFFFFFFFF))
    return b"".join(out)


def encode_png(array: np.ndarray, compress: Optional[bool] = None) -> bytes:
    """Encode a grey or RGB image as PNG bytes.

    Parameters
    ----------
    array : (H, W) or (H, W, 3), uint8 or uint16.
    compress : zlib level 1 with the "Up" filter (True), stored blocks (False), or
        whichever :func:`zlib_is_safe` allows (None, the default).
    """
    a = np.asarray(array)
    if a.dtype not in (np.uint8, np.uint16):
        raise TypeError(f"encode_png takes uint8 or uint16, got {a.dtype}")
    if a.ndim == 2:
        color_type, channels = 0, 1
    elif a.ndim == 3 and a.shape[2] == 3:
        color_type, channels = 2, 3
    else:
        raise ValueError(f"encode_png takes (H, W) or (H, W, 3), got {a.shape}")
    if compress is None:
        compress = zlib_is_safe()
    h, w = a.shape[:2]
    bit_depth = 8 if a.dtype == np.uint8 else 16
    raw = a.astype(">u2") if bit_depth == 16 else a
    rows = np.ascontiguousarray(raw).reshape(h, w * channels).view(np.uint8).reshape(h, -1)
    if compress:
        up = rows.copy()
        up[1:] = rows[1:] - rows[:-1]  # filter 2 (Up), modulo 256; row 0 has no row above
        filters = np.full((h, 1), 2, np.uint8)
        payload = np.concatenate([filters, up], axis=1).tobytes()
        # level 1: half the stored size on depth maps at a quarter of level 6's time
        stream = zlib.compress(payload, 1)
    else:
        payload = np.concatenate([np.zeros((h, 1), np.uint8), rows], axis=1).tobytes()
        stream = _stored_deflate(payload)

    def chunk(tag: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + tag + body + struct.pack(">I", zlib.crc32(tag + body) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", w, h, bit_depth, color_type, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header)
            + chunk(b"IDAT", stream) + chunk(b"IEND", b""))


def decode_png(data: bytes) -> np.ndarray:
    """Decode a PNG written by :func:`encode_png` (stored or compressed, filters None and Up).

    Returns (H, W) or (H, W, 3) uint8 / uint16. A compressed stream is inflated only
    when :func:`zlib_is_safe`; stored blocks need no decompressor.
    """
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise ValueError("not a PNG")
    pos, idat, header = 8, b"", None
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        tag, body = data[pos + 4:pos + 8], data[pos + 8:pos + 8 + length]
        pos += 12 + length
        if tag == b"IHDR":
            header = struct.unpack(">IIBBBBB", body)
        elif tag == b"IDAT":
            idat += body
    w, h, bit_depth, color_type = header[:4]
    raw, p = [], 2
    while True:
        final, n, _ = struct.unpack("<BHH", idat[p:p + 5])
        if final & 0b110:
            if not zlib_is_safe():
                raise ValueError("compressed PNG, and zlib is not safe in this process (see sfm_densify.imageio)")
            raw = [zlib.decompress(idat)]
            break
        raw.append(idat[p + 5:p + 5 + n])
        p += 5 + n
        if final & 1:
            break
    channels = 1 if color_type == 0 else 3
    lines = np.frombuffer(b"".join(raw), np.uint8).reshape(h, -1)
    filters, rows = lines[:, 0], lines[:, 1:].copy()
    if np.any((filters != 0) & (filters != 2)):
        raise ValueError("PNG filter other than None/Up: not written by encode_png")
    for r in range(1, h):  # undo Up, row by row (each adds the decoded row above)
        if filters[r] == 2:
            rows[r] += rows[r - 1]
    img = rows.view(">u2" if bit_depth == 16 else np.uint8).astype(np.uint16 if bit_depth == 16 else np.uint8)
    return img.reshape(h, w, channels) if channels == 3 else img.reshape(h, w)


#: the former name (it read only stored blocks)
decode_stored_png = decode_png


def read_png(path: Path | str) -> np.ndarray:
    """Read a grey PNG (uint8 or uint16) as written by this project or any other tool."""
    import cv2

    path = Path(path)
    data = np.fromfile(str(path), dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise ImageReadError(f"{path}: cannot decode the PNG")
    return img


class _StoredCompressor:
    """Stands in for a zlib (de)compressor object: the identity (see :func:`guard_numba_mangling`)."""

    def compress(self, data: bytes) -> bytes:
        return bytes(data)

    decompress = compress

    def flush(self, *args) -> bytes:
        return b""


class _ZlibFreeModule:
    """The part of the ``zlib`` module that numba's symbol mangling uses, without zlib."""

    Z_BEST_COMPRESSION = zlib.Z_BEST_COMPRESSION

    @staticmethod
    def compressobj(*args, **kwargs) -> _StoredCompressor:
        return _StoredCompressor()

    @staticmethod
    def decompressobj(*args, **kwargs) -> _StoredCompressor:
        return _StoredCompressor()


def guard_numba_mangling() -> bool:
    """In a process where zlib is not safe (pycolmap loaded first, module docstring),
    numba's JIT, which compresses each function's option summary with ``zlib`` only to
    build a symbol name, would abort on the first compilation. This replaces the
    ``zlib`` that ``numba.core.targetconfig`` sees by an identity codec: names are
    longer but as unique and deterministic. Returns True when it did so."""
    if zlib_is_safe():
        return False
    from numba.core import targetconfig

    targetconfig.zlib = _ZlibFreeModule
    return True
