"""Image reading and PNG encoding.

PNGs are encoded here without any zlib compressor. With pycolmap 4.2.1 imported
before cv2 (opencv-python-headless 5.1), ``deflateEnd`` resolves to a zlib whose
allocator does not match the one that set the stream up: ``cv2.imwrite`` of a PNG,
and Python's own ``zlib.compress`` too, abort the process (``free(): invalid
pointer``; seen here in a fresh virtual environment). So the PNG's deflate stream
is written with *stored* (uncompressed) blocks, which needs only the checksums
(``zlib.crc32`` / ``zlib.adler32``: pure functions, safe in any order). Files are
about H x W x bytes-per-pixel in size; any PNG reader reads them.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

from .errors import ImageReadError

__all__ = ["ImageReadError", "read_rgb", "encode_png", "decode_stored_png"]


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


def encode_png(array: np.ndarray) -> bytes:
    """Encode a grey or RGB image as PNG bytes (uncompressed deflate; see module notes).

    Parameters
    ----------
    array : (H, W) or (H, W, 3), uint8 or uint16.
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
    h, w = a.shape[:2]
    bit_depth = 8 if a.dtype == np.uint8 else 16
    raw = a.astype(">u2") if bit_depth == 16 else a
    rows = np.ascontiguousarray(raw).reshape(h, w * channels).view(np.uint8).reshape(h, -1)
    # filter type 0 (None) on every scanline
    payload = np.concatenate([np.zeros((h, 1), np.uint8), rows], axis=1).tobytes()

    def chunk(tag: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + tag + body + struct.pack(">I", zlib.crc32(tag + body) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", w, h, bit_depth, color_type, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header)
            + chunk(b"IDAT", _stored_deflate(payload)) + chunk(b"IEND", b""))


def decode_stored_png(data: bytes) -> np.ndarray:
    """Decode a PNG written by :func:`encode_png` without any zlib decompressor.

    Returns (H, W) or (H, W, 3) uint8 / uint16. Only the subset that
    :func:`encode_png` writes (stored blocks, filter 0, no interlace) is read.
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
            raise ValueError("compressed deflate block: not written by encode_png")
        raw.append(idat[p + 5:p + 5 + n])
        p += 5 + n
        if final & 1:
            break
    channels = 1 if color_type == 0 else 3
    rows = np.frombuffer(b"".join(raw), np.uint8).reshape(h, -1)[:, 1:]
    img = rows.copy().view(">u2" if bit_depth == 16 else np.uint8).astype(
        np.uint16 if bit_depth == 16 else np.uint8)
    return img.reshape(h, w, channels) if channels == 3 else img.reshape(h, w)


def read_png(path: Path | str) -> np.ndarray:
    """Read a grey PNG (uint8 or uint16) as written by this project or any other tool."""
    import cv2

    path = Path(path)
    data = np.fromfile(str(path), dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise ImageReadError(f"{path}: cannot decode the PNG")
    return img
