"""Image reading and PNG encoding.

PNGs are encoded here with Python's own ``zlib`` rather than ``cv2.imwrite``:
with pycolmap 4.2.1 imported before cv2, ``cv2.imwrite`` of a PNG has been seen
to abort the process (``free(): invalid pointer`` in zlib). Encoding ourselves
makes PNG writing independent of import order.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np


class ImageReadError(ValueError):
    """An image file is missing or cannot be decoded; the message names the file."""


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


def encode_png(array: np.ndarray, compression: int = 6) -> bytes:
    """Encode a grey or RGB image as PNG bytes.

    Parameters
    ----------
    array : (H, W) or (H, W, 3), uint8 or uint16.
    compression : zlib level 0-9.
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
    rows = raw.reshape(h, w * channels).view(np.uint8).reshape(h, -1)
    # filter type 0 (None) on every scanline
    payload = np.concatenate([np.zeros((h, 1), np.uint8), rows], axis=1).tobytes()

    def chunk(tag: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + tag + body + struct.pack(">I", zlib.crc32(tag + body) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", w, h, bit_depth, color_type, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header)
            + chunk(b"IDAT", zlib.compress(payload, compression)) + chunk(b"IEND", b""))
