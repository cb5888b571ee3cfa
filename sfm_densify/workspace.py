"""The output folder of a run: its layout, and the rules that keep it and its neighbours safe.

Layout of ``OUT``
-----------------
* ``depth/<image name>.npy``: float32 (H, W) camera z, 0 = no value, at the undistorted
  view's resolution; ``<image name>`` is the normalised COLMAP name with its extension
  and sub-folders (``depth/left/0001.jpg.npy``). Written last for a view: its presence
  with a ``done`` line in ``views.jsonl`` marks the view finished.
* ``depth/<image name>.png``: the same as a 16-bit PNG, depth = value x ``depth_unit``
  from ``depth/png_scale.json`` (0 = no value).
* ``confidence/<image name>.png``: uint8, how many neighbouring views agree with each
  pixel's depth.
* ``cameras.json``: per output view its undistorted K, pose (output units) and original
  camera; ``sparse/``: the same as a COLMAP binary model (PINHOLE cameras, no points).
* ``scene_stats.json``: the SfM depth statistics, each view's covisible neighbours and the ground plane.
* ``views.jsonl``, ``report.json``, ``run.json``: see :mod:`sfm_densify.report`.
* ``fused.ply``, ``mesh.ply``: the fused point cloud and mesh.
* ``.sfm-densify/``: this tool's bookkeeping: ``lock`` (the run holding the folder),
  ``manifest.txt`` (every file and folder this tool created here), ``commit.json``
  (present only while a set of final files is being renamed into place).

Safety rules
------------
* ``OUT`` is resolved once (symbolic links included); every output path is proven to
  lie inside it, and no folder inside it may be a symbolic link.
* ``OUT`` may neither contain nor lie inside the input model or image folder.
* One run at a time: an exclusive ``flock`` on ``.sfm-densify/lock``; a second run is
  refused at once with the holder's PID and start time.
* ``overwrite`` deletes only what ``manifest.txt`` lists (files, then the folders this
  tool created when they are empty), never a folder it did not create.
* The fusion stage's final files are written under temporary names and renamed into
  place after one atomic write of ``commit.json``; a run that finds ``commit.json``
  finishes the renames first, so the final set is always from one run.
* Temporary files of killed runs (``.sfmd-tmp.*``) are removed by the next run.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import re
import shutil
import socket
import time
from contextlib import contextmanager
from pathlib import Path, PurePosixPath
from typing import Any, Iterable, Iterator, Optional

from . import export
from .errors import DensifyError, SceneError
from .report import ViewRecord, read_view_records

logger = logging.getLogger(__name__)

RUN_FILE = "run.json"
REPORT_FILE = "report.json"
VIEWS_FILE = "views.jsonl"
CAMERAS_FILE = "cameras.json"
SCENE_STATS_FILE = "scene_stats.json"
STATE_DIR = ".sfm-densify"
MANIFEST_FILE = "manifest.txt"
LOCK_FILE = "lock"
COMMIT_FILE = "commit.json"

#: The top-level names this tool writes (a folder holding any of them without a manifest
#: is not taken over).
OUTPUTS = ("depth", "confidence", "photometric", "sparse", "fused.ply", "mesh.ply", REPORT_FILE, RUN_FILE,
           CAMERAS_FILE, VIEWS_FILE, SCENE_STATS_FILE, "preview.jpg", "colmap", "3dgs", "nerfstudio")


# ---------------------------------------------------------------------------- names


def normalize_image_name(name: str) -> str:
    """The relative output path of a COLMAP image name.

    Backslashes count as separators, empty and ``.`` components are dropped. Raises
    :class:`~sfm_densify.errors.SceneError` for an empty or absolute name, a drive
    letter, a NUL character or a ``..`` component.
    """
    if not isinstance(name, str) or not name or "\x00" in name:
        raise SceneError(f"image name {name!r} is empty or holds a NUL character")
    n = name.replace("\\", "/")
    if n.startswith("/") or re.match(r"^[A-Za-z]:", n):
        raise SceneError(f"image name {name!r} is absolute")
    parts = [p for p in n.split("/") if p not in ("", ".")]
    if ".." in parts:
        raise SceneError(f"image name {name!r} leaves the image folder ('..')")
    if not parts:
        raise SceneError(f"image name {name!r} names no file")
    return "/".join(parts)


def check_image_names(names: Iterable[str]) -> dict[str, str]:
    """Normalise every image name; refuse hostile names and collisions before any work.

    Collisions are checked after normalisation and case-insensitively (an output folder
    may sit on a case-insensitive file system).

    Returns
    -------
    name -> normalised name.

    Raises
    ------
    SceneError : listing every offending name.
    """
    out, bad = {}, []
    for name in names:
        try:
            out[name] = normalize_image_name(name)
        except SceneError as exc:
            bad.append(str(exc))
    by_key: dict[str, list[str]] = {}
    for name, norm in out.items():
        by_key.setdefault(norm.casefold(), []).append(name)
    for group in by_key.values():
        if len(group) > 1:
            bad.append("image names " + ", ".join(repr(g) for g in sorted(group)) + " collide (same output file)")
    if bad:
        raise SceneError(f"the model has {len(bad)} unusable image name(s), refusing the whole model: "
                         + "; ".join(bad))
    return out


# ---------------------------------------------------------------------------- locks

_held_locks: dict[str, tuple[int, int]] = {}  # resolved lock path -> (fd, depth)


# ---------------------------------------------------------------------------- workspace


class Workspace:
    """Paths and bookkeeping of one output folder.

    Parameters
    ----------
    root : the output folder; resolved once (symbolic links included), created on
        :meth:`open`.
    """

    def __init__(self, root: Path | str):
        self.root = Path(root).expanduser().resolve()
        self._recorded: Optional[set[str]] = None

    # ------------------------------------------------------------ paths

    def __truediv__(self, name: str) -> Path:
        return self.path(name)

    @property
    def state_dir(self) -> Path:
        return self.root / STATE_DIR

    def path(self, rel: str) -> Path:
        """``root / rel``, proven to stay inside ``root`` with no symbolic link on the way.

        Raises :class:`~sfm_densify.errors.DensifyError` naming the offending component.
        """
        parts = PurePosixPath(rel).parts
        if not parts or PurePosixPath(rel).is_absolute() or ".." in parts:
            raise DensifyError(f"output path {rel!r} would leave {self.root}")
        p = self.root
        for part in parts:
            p = p / part
            if p.is_symlink():
                raise DensifyError(f"{p} is a symbolic link; sfm-densify does not write through links inside "
                                   f"its output folder (remove it or choose another OUT)")
        return p

    def depth_paths(self, name: str) -> tuple[Path, Path]:
        """(npy, png) paths of a view's depth (``name``: COLMAP image name)."""
        rel = normalize_image_name(name)
        return self.path(f"depth/{rel}.npy"), self.path(f"depth/{rel}.png")

    def confidence_path(self, name: str) -> Path:
        return self.path(f"confidence/{normalize_image_name(name)}.png")

    def photometric_path(self, name: str) -> Path:
        """``photometric/<name>.png``: the multi-view stage's photometric score (uint8, 255 x NCC)."""
        return self.path(f"photometric/{normalize_image_name(name)}.png")

    # ------------------------------------------------------------ manifest

    def _load_manifest(self) -> set[str]:
        if self._recorded is None:
            f = self.state_dir / MANIFEST_FILE
            self._recorded = set(f.read_text().splitlines()) if f.exists() else set()
        return self._recorded

    def _record(self, kind: str, p: Path) -> None:
        line = f"{kind} {p.relative_to(self.root).as_posix()}"
        rec = self._load_manifest()
        if line in rec:
            return
        self.state_dir.mkdir(exist_ok=True)
        with open(self.state_dir / MANIFEST_FILE, "a") as fh:
            fh.write(line + "\n")
        rec.add(line)

    def ensure_dir(self, p: Path) -> None:
        """Create ``p`` (inside root) and its missing parents, recording each in the manifest."""
        missing = []
        q = p
        while q != self.root and not q.exists():
            missing.append(q)
            q = q.parent
        for q in reversed(missing):
            self._record("d", q)
            try:
                q.mkdir(mode=export.dir_mode())
            except FileExistsError:
                pass
        if not p.is_dir():
            raise DensifyError(f"{p} exists and is not a folder")

    def prepare_file(self, p: Path) -> Path:
        """Make a file path ready for writing: parents created, the file recorded."""
        self.ensure_dir(p.parent)
        self._record("f", p)
        return p

    # ------------------------------------------------------------ writing

    def write_bytes(self, rel_or_path: str | Path, data: bytes) -> Path:
        p = rel_or_path if isinstance(rel_or_path, Path) else self.path(rel_or_path)
        export.write_bytes(self.prepare_file(p), data)
        return p

    def write_json(self, rel: str, obj: Any) -> Path:
        return self.write_bytes(rel, (json.dumps(obj, indent=2) + "\n").encode())

    def write_depth(self, name: str, depth, depth_unit: float, png_bytes: Optional[bytes] = None) -> Path:
        npy, png = self.depth_paths(name)
        self.prepare_file(png)
        self.prepare_file(npy)
        export.write_depth(npy, png, depth, depth_unit, png_bytes)
        return npy

    def write_sparse_model(self, views: list, scale: float) -> None:
        final = self.path("sparse")
        self._record("d", final)
        for f in export.write_sparse_model(final, views, scale):
            self._record("f", f)

    def append_line(self, rel: str, line: str) -> None:
        """Append one line (flushed and synced) to a log file such as ``views.jsonl``."""
        p = self.prepare_file(self.path(rel))
        try:
            with open(p, "a") as fh:
                fh.write(line + "\n")
                fh.flush()
                os.fsync(fh.fileno())
        except OSError as exc:
            if exc.errno in (28, 122):
                raise DensifyError(f"disk full while writing {p} ({exc.strerror})") from exc
            raise

    # ------------------------------------------------------------ final set

    def commit(self, files: dict[str, bytes], remove: Iterable[str] = (), staged: Optional[dict[str, Path]] = None
               ) -> None:
        """Replace a set of final files together (and delete ``remove``, relative paths).

        Each file is written to a temporary name beside its final one; then
        ``commit.json`` (the list of renames) is written in one atomic rename; then the
        renames are carried out and ``commit.json`` is removed. A run interrupted after
        the commit point finishes the renames on its next start (:meth:`recover`); one
        interrupted before it leaves only temporary files, which are removed.
        ``staged``: final relative path -> a temporary file already written beside it
        (see :func:`sfm_densify.export.stage_bytes`), renamed with the others.
        """
        staged = dict(staged or {})
        for rel in staged:
            self.prepare_file(self.path(rel))
        try:
            for rel, data in files.items():
                p = self.prepare_file(self.path(rel))
                staged[rel] = export.stage_bytes(p, data)
        except BaseException:
            for tmp in staged.values():
                tmp.unlink(missing_ok=True)
            raise
        log = {"renames": [[str(tmp.relative_to(self.root)), rel] for rel, tmp in staged.items()],
               "remove": [str(r) for r in remove], "time": time.time()}
        self.state_dir.mkdir(exist_ok=True)
        export.write_json(self.state_dir / COMMIT_FILE, log)
        self._apply_commit(log)

    def _apply_commit(self, log: dict) -> None:
        for tmp, final in log["renames"]:
            src = self.root / tmp
            if src.exists():
                os.replace(src, self.path(final))
        for rel in log.get("remove", []):
            p = self.path(rel)
            if p.is_file() and f"f {rel}" in self._load_manifest():
                p.unlink()
        (self.state_dir / COMMIT_FILE).unlink(missing_ok=True)

    def recover(self) -> None:
        """Finish the renames of a commit that a killed run left half done."""
        f = self.state_dir / COMMIT_FILE
        if not f.exists():
            return
        try:
            log = json.loads(f.read_text())
            renames = log["renames"]
            assert isinstance(renames, list)
        except (ValueError, KeyError, AssertionError, TypeError):
            logger.warning("%s: unreadable commit record, ignored (the final files are rewritten)", f)
            f.unlink()
            return
        logger.warning("%s: finishing the final files of an interrupted run", self.root)
        self._apply_commit(log)

    def clean_temporaries(self) -> int:
        """Remove ``.sfmd-tmp.*`` files and folders left by killed runs in this tool's folders."""
        folders = {self.root} | {self.root / line[2:] for line in self._load_manifest() if line.startswith("d ")}
        n = 0
        for d in folders:
            if not d.is_dir() or d.is_symlink():
                continue
            for p in d.iterdir():
                if p.name.startswith(export.TMP_PREFIX) and not p.is_symlink():
                    shutil.rmtree(p) if p.is_dir() else p.unlink()
                    n += 1
        if n:
            logger.info("%s: removed %d temporary file(s) of an interrupted run", self.root, n)
        return n

    # ------------------------------------------------------------ opening

    @contextmanager
    def open(self, inputs: Iterable[Path] = ()) -> Iterator["Workspace"]:
        """Hold the folder for a stage: check it against the inputs, take the lock,
        finish an interrupted commit and remove stale temporary files.

        Re-entrant within one process (``densify`` holds it across both stages).

        Parameters
        ----------
        inputs : folders the run reads (model, images) that ``OUT`` must neither be nor
            contain nor lie inside.
        """
        for inp in inputs:
            inp = Path(inp).expanduser().resolve()
            if self.root == inp or self.root.is_relative_to(inp) or inp.is_relative_to(self.root):
                raise DensifyError(
                    f"output folder {self.root} overlaps the input folder {inp}: writing there could replace "
                    "the input; choose an output folder outside the model and image folders")
        if self.root.exists() and not self.root.is_dir():
            raise DensifyError(f"{self.root} exists and is not a folder")
        self.root.mkdir(parents=True, exist_ok=True)
        if (self.root / STATE_DIR).is_symlink():
            raise DensifyError(f"{self.root / STATE_DIR} is a symbolic link; refusing to use it")
        self.state_dir.mkdir(exist_ok=True)
        key = str(self.state_dir / LOCK_FILE)
        if key in _held_locks:
            fd, depth = _held_locks[key]
            _held_locks[key] = (fd, depth + 1)
            try:
                yield self
            finally:
                fd, depth = _held_locks[key]
                _held_locks[key] = (fd, depth - 1)
            return
        fd = os.open(key, os.O_RDWR | os.O_CREAT, export.file_mode())
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 4096, 0).decode(errors="replace")
            os.close(fd)
            try:
                info = json.loads(holder)
                who = (f"pid {info.get('pid')} on {info.get('host')}, started "
                       f"{time.strftime('%Y-%m-%d %H:%M:%S', time.localtime(info.get('started', 0)))}")
            except ValueError:
                who = "unknown process"
            raise DensifyError(f"{self.root} is in use by another sfm-densify run ({who}); wait for it to "
                               "finish or choose another output folder") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                                  "started": time.time()}).encode(), 0)
        _held_locks[key] = (fd, 1)
        try:
            self.recover()
            self.clean_temporaries()
            yield self
        finally:
            _held_locks.pop(key, None)
            os.ftruncate(fd, 0)
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)

    # ------------------------------------------------------------ JSON files

    def read_json(self, name: str, default: Any = None, *, kind: type = dict) -> Any:
        """A JSON file of the folder; ``default`` when it is absent. A file that cannot be
        parsed, or is not of ``kind``, raises :class:`DensifyError` naming it."""
        p = self.path(name)
        if not p.exists():
            return default
        try:
            obj = json.loads(p.read_text())
        except (ValueError, UnicodeDecodeError) as exc:
            raise DensifyError(f"{p}: unreadable ({exc}); use --overwrite to start afresh") from exc
        if kind is not None and not isinstance(obj, kind):
            raise DensifyError(f"{p}: holds a {type(obj).__name__}, not a {kind.__name__}; use --overwrite "
                               "to start afresh")
        return obj

    def update_report(self, **parts) -> dict:
        """Merge ``parts`` into ``report.json`` (read, update, atomic rewrite); returns it."""
        report = self.read_json(REPORT_FILE, {}) or {}
        report.update(parts)
        self.write_json(REPORT_FILE, report)
        return report

    def view_records(self) -> dict[str, ViewRecord]:
        p = self.path(VIEWS_FILE)
        try:
            return read_view_records(p)
        except ValueError as exc:
            raise DensifyError(f"{exc}; use --overwrite to start afresh") from exc

    # ------------------------------------------------------------ resume

    def prepare(self, signature: dict, inputs: dict, overwrite: bool) -> dict[str, ViewRecord]:
        """Check that the folder may be resumed (or clear it) and record the signature.

        Parameters
        ----------
        signature : the depth options a resumed run must share (JSON-ready).
        inputs : what the run reads (informational; changed inputs are found per view).
        overwrite : delete this tool's previous outputs first (what the manifest lists).

        Returns
        -------
        The previous run's view records (empty when starting afresh).

        Raises
        ------
        DensifyError : the folder holds a run with other options, or outputs this tool
            did not record (another tool's, or an older version's).
        """
        if overwrite:
            self._delete_recorded()
        else:
            previous = self.read_json(RUN_FILE)
            if previous is not None:
                sig = previous.get("signature")
                if not isinstance(sig, dict):
                    raise DensifyError(f"{self.path(RUN_FILE)}: its signature is not a mapping; use --overwrite "
                                       "to start afresh")
                diff = _differences(sig, signature)
                if diff:
                    raise DensifyError(
                        f"{self.root} holds a previous run with other options ({', '.join(diff)}); "
                        "use --overwrite to replace it or choose another output folder")
        recorded = {line[2:] for line in self._load_manifest()}
        unknown = [n for n in OUTPUTS if (self.root / n).exists() and n not in recorded]
        if unknown:
            raise DensifyError(f"{self.root} holds {', '.join(unknown)} that sfm-densify did not record as its "
                               "own; choose an empty output folder (or remove those yourself)")
        self.write_json(RUN_FILE, {"signature": signature, "inputs": inputs, "version": 3})
        return {} if overwrite else self.view_records()

    def _delete_recorded(self) -> None:
        lines = sorted(self._load_manifest())
        files = [self.root / ln[2:] for ln in lines if ln.startswith("f ")]
        dirs = [self.root / ln[2:] for ln in lines if ln.startswith("d ")]
        for f in files:
            if f.is_symlink() or f.is_file():
                f.unlink()
        kept = []
        for d in sorted(dirs, key=lambda p: len(p.parts), reverse=True):
            if d.is_dir() and not d.is_symlink():
                for p in d.iterdir():
                    if p.name.startswith(export.TMP_PREFIX) and not p.is_symlink():
                        shutil.rmtree(p) if p.is_dir() else p.unlink()
                try:
                    d.rmdir()
                except OSError:
                    logger.warning("%s: kept (it holds files sfm-densify did not write)", d)
                    kept.append(d)
        (self.state_dir / MANIFEST_FILE).unlink(missing_ok=True)
        self._recorded = set()
        for d in sorted(kept, key=lambda p: len(p.parts)):
            self._record("d", d)  # still this tool's folder, with someone else's files in it


def _differences(a: dict, b: dict, prefix: str = "") -> list[str]:
    """Names of the entries that differ between two signatures (nested dicts flattened)."""
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict) and k not in ("prior", "refiner"):
            out += _differences(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k}")
    return out
