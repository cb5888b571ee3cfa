"""The output folder of a run: its layout, and the rules for reusing or replacing it.

Layout of ``OUT``
-----------------
* ``depth/<image name>.npy``: float32 (H, W) camera z, 0 = no value, at the undistorted
  view's resolution; ``<image name>`` is the COLMAP name with its extension and
  sub-folders (``depth/left/0001.jpg.npy``). Written last for a view: its presence (with
  a ``done`` line in ``views.jsonl``) marks the view finished.
* ``depth/<image name>.png``: the same as a 16-bit PNG, depth = value x ``depth_unit``
  from ``depth/png_scale.json`` (0 = no value).
* ``confidence/<image name>.png``: uint8, how many neighbouring views agree with each
  pixel's depth.
* ``cameras.json``: per output view its undistorted K, pose (output units) and original
  camera; ``sparse/``: the same as a COLMAP binary model (PINHOLE cameras, no points).
* ``scene_stats.json``: the SfM depth statistics and each view's covisible neighbours,
  which the fusion stage reads.
* ``views.jsonl``: one record per view (:mod:`sfm_densify.report`); ``report.json``: the
  totals and settings of each stage; ``run.json``: the resume signature.
* ``fused.ply``, ``mesh.ply``: the fused point cloud and mesh.

A folder holding a run with the same signature is resumed (finished views are kept),
one with another signature is refused naming the differing options, and
``overwrite=True`` deletes this tool's outputs first.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path
from typing import Any, Optional

from . import export
from .errors import DensifyError
from .report import ViewRecord, read_view_records

logger = logging.getLogger(__name__)

RUN_FILE = "run.json"
REPORT_FILE = "report.json"
VIEWS_FILE = "views.jsonl"
CAMERAS_FILE = "cameras.json"
SCENE_STATS_FILE = "scene_stats.json"

#: Everything this tool writes at the top of ``OUT`` (what ``overwrite`` removes).
OUTPUTS = ("depth", "confidence", "sparse", "fused.ply", "mesh.ply", REPORT_FILE, RUN_FILE, CAMERAS_FILE,
           VIEWS_FILE, SCENE_STATS_FILE)


class Workspace:
    """Paths and bookkeeping of one output folder.

    Parameters
    ----------
    root : the output folder (created when needed).
    """

    def __init__(self, root: Path | str):
        self.root = Path(root)

    # ------------------------------------------------------------ paths

    def __truediv__(self, name: str) -> Path:
        return self.root / name

    @property
    def depth_dir(self) -> Path:
        return self.root / "depth"

    def depth_paths(self, image_name: str) -> tuple[Path, Path]:
        """(npy, png) paths of a view's depth."""
        base = self.depth_dir / image_name
        return base.with_name(base.name + ".npy"), base.with_name(base.name + ".png")

    def confidence_path(self, image_name: str) -> Path:
        return self.root / "confidence" / f"{image_name}.png"

    # ------------------------------------------------------------ JSON files

    def read_json(self, name: str, default: Any = None) -> Any:
        """A JSON file of the folder; ``default`` when it is absent. A file that cannot be
        parsed raises :class:`DensifyError` naming it."""
        p = self.root / name
        if not p.exists():
            return default
        try:
            return json.loads(p.read_text())
        except ValueError as exc:
            raise DensifyError(f"{p}: unreadable ({exc}); use --overwrite to start afresh") from exc

    def update_report(self, **parts) -> dict:
        """Merge ``parts`` into ``report.json`` (read, update, atomic rewrite); returns it."""
        report = self.read_json(REPORT_FILE, {}) or {}
        if not isinstance(report, dict):
            report = {}
        report.update(parts)
        export.write_json(self.root / REPORT_FILE, report)
        return report

    def view_records(self) -> dict[str, ViewRecord]:
        return read_view_records(self.root / VIEWS_FILE)

    # ------------------------------------------------------------ resume

    def prepare(self, signature: dict, overwrite: bool) -> dict[str, ViewRecord]:
        """Create the folder or check that it may be resumed; record the signature.

        Parameters
        ----------
        signature : what a resumed run must share (JSON-ready).
        overwrite : delete this tool's previous outputs first.

        Returns
        -------
        The previous run's view records (empty when starting afresh).

        Raises
        ------
        DensifyError : the folder holds a run with another signature, or files that are
            not from sfm-densify.
        """
        self.root.mkdir(parents=True, exist_ok=True)
        run_file = self.root / RUN_FILE
        if overwrite:
            for name in OUTPUTS:
                p = self.root / name
                if p.is_dir():
                    shutil.rmtree(p)
                elif p.exists():
                    p.unlink()
        elif run_file.exists():
            previous = self.read_json(RUN_FILE)
            if not isinstance(previous, dict) or not isinstance(previous.get("signature"), dict):
                raise DensifyError(f"{run_file}: not a run record; use --overwrite to start afresh")
            diff = _differences(previous["signature"], signature)
            if diff:
                raise DensifyError(
                    f"{self.root} holds a previous run with other options ({', '.join(diff)}); "
                    "use --overwrite to replace it or choose another output folder")
        elif any((self.root / n).exists() for n in ("depth", "fused.ply", REPORT_FILE)):
            raise DensifyError(f"{self.root} holds files that are not from sfm-densify; use --overwrite")
        export.write_json(run_file, {"signature": signature, "version": 2})
        return {} if overwrite else self.view_records()


def _differences(a: dict, b: dict, prefix: str = "") -> list[str]:
    """Names of the entries that differ between two signatures (nested dicts flattened)."""
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict) and k != "prior" and k != "refiner":
            out += _differences(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k}" if prefix != "depth." else k)
    return out


def find_depth(ws: Workspace, image_name: str) -> Optional[Path]:
    """The view's depth .npy when it exists."""
    npy = ws.depth_paths(image_name)[0]
    return npy if npy.exists() else None
