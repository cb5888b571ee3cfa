"""Structural checks of COLMAP model files before pycolmap reads them.

pycolmap trusts the counts stored in a binary model: a zero-byte or truncated
``points3D.bin`` can make it allocate for a count read from garbage and exhaust memory
before it fails, and a truncated ``cameras.bin`` can be read "successfully" with wrong
parameters. So every binary file is walked here record by record, without decoding
the payload: each count must fit in the bytes that remain, variable-length parts
(names, observation lists, tracks) must end inside the file, and the last record must
end exactly at the end of the file. The walk reads the file through a memory map and
allocates nothing per record, so it takes a fraction of a second and bounded memory
even for large models; an error names the file, the record and what is wrong.

Text models are checked where the text can show truncation: the ``# Number of ...``
header counts against the data lines, and a last line without its newline.

Binary layouts (little endian), as pycolmap 4 writes them:

* ``cameras.bin``: u64 count; per camera u32 id, i32 model id, u64 width, u64 height,
  f64 params[n(model)].
* ``images.bin``: u64 count; per image u32 id, f64 q[4], f64 t[3], u32 camera id, a
  NUL-terminated name, u64 n, then n x (f64 x, f64 y, i64 point3D id).
* ``points3D.bin``: u64 count; per point u64 id, f64 xyz[3], u8 rgb[3], f64 error,
  u64 track length L, then L x (u32 image id, u32 point2D index).
* ``frames.bin``: u64 count; per frame u32 id, u32 rig id, f64 pose[7], u32 n, then
  n x (i32 sensor type, u32 sensor id, u64 data id).
* ``rigs.bin``: u64 count; per rig at least u32 id and u32 sensor count.
"""

from __future__ import annotations

import mmap
import re
import struct
from pathlib import Path

from .errors import SceneError

__all__ = ["check_model_files", "camera_param_counts"]

_U64 = struct.Struct("<Q")
_U32 = struct.Struct("<I")
_I32 = struct.Struct("<i")
#: Longest image name accepted in images.bin (bytes); real names are far shorter.
MAX_NAME_BYTES = 4096
#: Largest image side accepted in cameras.bin (pixels).
MAX_IMAGE_SIDE = 1 << 20

_param_counts: dict[int, int] = {}


def camera_param_counts() -> dict[int, int]:
    """COLMAP camera model id -> number of parameters, from pycolmap itself."""
    if not _param_counts:
        import pycolmap

        for m in pycolmap.CameraModelId.__members__.values():
            if int(m.value) < 0:
                continue
            cam = pycolmap.Camera.create_from_model_id(1, m, 1.0, 1, 1)
            _param_counts[int(m.value)] = len(cam.params)
    return _param_counts


class _Reader:
    """Bounds-checked cursor over a memory-mapped file."""

    def __init__(self, path: Path, data):
        self.path, self.data, self.pos, self.size = path, data, 0, len(data)

    def fail(self, what: str) -> SceneError:
        return SceneError(f"{self.path}: {what} (file of {self.size} bytes; truncated or not a COLMAP model file)")

    def need(self, n: int, what: str) -> None:
        if n < 0 or self.pos + n > self.size:
            raise self.fail(f"{what} needs {n} more bytes at offset {self.pos}, only {self.size - self.pos} remain")

    def u64(self, what: str) -> int:
        self.need(8, what)
        (v,) = _U64.unpack_from(self.data, self.pos)
        self.pos += 8
        return v

    def u32(self, what: str) -> int:
        self.need(4, what)
        (v,) = _U32.unpack_from(self.data, self.pos)
        self.pos += 4
        return v

    def i32(self, what: str) -> int:
        self.need(4, what)
        (v,) = _I32.unpack_from(self.data, self.pos)
        self.pos += 4
        return v

    def skip(self, n: int, what: str) -> None:
        self.need(n, what)
        self.pos += n

    def count(self, min_record: int, what: str) -> int:
        n = self.u64(f"the {what} count")
        if n * min_record > self.size - self.pos:
            raise self.fail(f"it declares {n} {what}, which need at least {n * min_record} bytes, "
                            f"but {self.size - self.pos} remain")
        return n

    def end(self) -> None:
        if self.pos != self.size:
            raise self.fail(f"{self.size - self.pos} unexpected bytes after the last record at offset {self.pos}")


def _cameras(r: _Reader) -> None:
    counts = camera_param_counts()
    n = r.count(4 + 4 + 8 + 8, "cameras")
    for k in range(n):
        r.u32(f"camera {k} id")
        model = r.i32(f"camera {k} model")
        if model not in counts:
            raise r.fail(f"camera {k} has unknown model id {model}")
        w, h = r.u64(f"camera {k} width"), r.u64(f"camera {k} height")
        if not (0 < w <= MAX_IMAGE_SIDE and 0 < h <= MAX_IMAGE_SIDE):
            raise r.fail(f"camera {k} has size {w}x{h}")
        r.skip(8 * counts[model], f"camera {k} parameters")
    r.end()


def _images(r: _Reader) -> None:
    n = r.count(4 + 56 + 4 + 1 + 8, "images")
    for k in range(n):
        r.skip(4 + 56 + 4, f"image {k} header")
        end = r.data.find(b"\0", r.pos, min(r.size, r.pos + MAX_NAME_BYTES + 1))
        if end < 0:
            raise r.fail(f"image {k} has no NUL-terminated name within {MAX_NAME_BYTES} bytes at offset {r.pos}")
        r.pos = end + 1
        m = r.u64(f"image {k} point count")
        r.skip(24 * m, f"image {k}'s {m} points")
    r.end()


def _points3d(r: _Reader) -> None:
    n = r.count(8 + 24 + 3 + 8 + 8, "points")
    data, pos, size, unpack = r.data, r.pos, r.size, _U64.unpack_from
    for k in range(n):
        if pos + 51 > size:
            r.pos = pos
            raise r.fail(f"point {k} of {n} ends past the end of the file")
        (length,) = unpack(data, pos + 43)
        pos += 51 + 8 * length
        if pos > size:
            r.pos = pos - 8 * length
            raise r.fail(f"point {k} declares a track of {length} observations past the end of the file")
    r.pos = pos
    r.end()


def _frames(r: _Reader) -> None:
    n = r.count(4 + 4 + 56 + 4, "frames")
    for k in range(n):
        r.skip(4 + 4 + 56, f"frame {k} header")
        m = r.u32(f"frame {k} data count")
        r.skip(16 * m, f"frame {k}'s {m} data ids")
    r.end()


def _rigs(r: _Reader) -> None:
    r.count(4 + 4, "rigs")


_BINARY = {"cameras": _cameras, "images": _images, "points3D": _points3d, "frames": _frames, "rigs": _rigs}
_TEXT_COUNTS = {"cameras": (r"#\s*Number of cameras:\s*(\d+)", 1), "images": (r"#\s*Number of images:\s*(\d+)", 2),
                "points3D": (r"#\s*Number of points:\s*(\d+)", 1), "frames": (r"#\s*Number of frames:\s*(\d+)", 1),
                "rigs": (r"#\s*Number of rigs:\s*(\d+)", 1)}


def _check_binary(path: Path, walk) -> None:
    size = path.stat().st_size
    if size == 0:
        raise SceneError(f"{path}: empty file (0 bytes), not a COLMAP model file")
    with open(path, "rb") as fh, mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as data:
        walk(_Reader(path, data))


def _check_text(path: Path, kind: str) -> None:
    size = path.stat().st_size
    if size == 0:
        raise SceneError(f"{path}: empty file (0 bytes), not a COLMAP model file")
    text = path.read_bytes()
    if not text.endswith(b"\n"):
        raise SceneError(f"{path}: the last line has no newline: the file is truncated")
    lines = text.decode("utf-8", errors="replace").split("\n")[:-1]
    pattern, per_record = _TEXT_COUNTS[kind]
    declared = None
    for line in lines:
        if line.startswith("#"):
            m = re.match(pattern, line)
            if m:
                declared = int(m.group(1))
        elif declared is None and line.strip():
            break  # data before any count: nothing to compare
    if declared is None:
        return
    data_lines = [ln for ln in lines if not ln.startswith("#")]
    if kind != "images":
        data_lines = [ln for ln in data_lines if ln.strip()]
    if len(data_lines) != declared * per_record:
        raise SceneError(f"{path}: the header declares {declared} {kind} but the file has "
                         f"{len(data_lines)} data lines (expected {declared * per_record}): truncated or edited")


def check_model_files(model_dir: Path | str) -> str:
    """Check the structure of a COLMAP model's files; return ``"bin"`` or ``"txt"``.

    Parameters
    ----------
    model_dir : folder with ``cameras``, ``images`` and ``points3D`` (``.bin`` or ``.txt``),
        optionally ``rigs`` and ``frames``. Binary files are preferred when both exist, as
        COLMAP does.

    Raises
    ------
    SceneError : naming the first file that is empty, truncated or malformed.
    """
    model_dir = Path(model_dir)
    ext = "bin" if all((model_dir / f"{n}.bin").is_file() for n in ("cameras", "images", "points3D")) else "txt"
    for name, walk in _BINARY.items():
        path = model_dir / f"{name}.{ext}"
        if not path.is_file():
            continue
        if ext == "bin":
            _check_binary(path, walk)
        else:
            _check_text(path, name)
    return ext


def model_counts(model_dir: Path | str) -> tuple[int, int]:
    """(registered images, 3D points) as a model's headers declare them, without reading it.

    Binary files: the leading record counts; text files: the data lines (images take two).
    """
    model_dir = Path(model_dir)
    if all((model_dir / f"{n}.bin").is_file() for n in ("cameras", "images", "points3D")):
        out = []
        for name in ("images", "points3D"):
            with open(model_dir / f"{name}.bin", "rb") as f:
                head = f.read(8)
            out.append(int(struct.unpack("<Q", head)[0]) if len(head) == 8 else 0)
        return out[0], out[1]
    out = []
    for name, per in (("images", 2), ("points3D", 1)):
        lines = [ln for ln in (model_dir / f"{name}.txt").read_text(errors="replace").splitlines()
                 if not ln.startswith("#")]
        if name == "points3D":
            lines = [ln for ln in lines if ln.strip()]
        out.append(len(lines) // per)
    return out[0], out[1]
