"""What a run reports: one record per view, and the totals of each stage.

* ``OUT/views.jsonl``: one JSON line per view (a :class:`ViewRecord`), appended as each
  view finishes, so an interrupted run keeps what it finished. When a view is redone
  (a resumed run retrying a skipped view), its newer line wins.
* ``OUT/report.json``: the totals and the settings, written once at the end of each
  stage (``depth`` by the depth stage, ``fusion`` by the fusion stage).

Every field is documented here; the README's "Outputs" section shows an example.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Iterable, Optional

logger = logging.getLogger(__name__)

DONE = "done"
SKIPPED = "skipped"


@dataclass
class HeldoutScore:
    """Depth error of one view at the SfM observations withheld from its input.

    Attributes
    ----------
    observations : withheld observations in the view.
    predicted : those that fell on a pixel with depth.
    rel : mean |depth - z| / z over the predicted ones (None if none).
    delta1 : share of the predicted ones with max(depth / z, z / depth) < 1.25 (None if none).
    """

    observations: int
    predicted: int = 0
    rel: Optional[float] = None
    delta1: Optional[float] = None


@dataclass
class ViewRecord:
    """One view's outcome in the depth stage (one line of ``OUT/views.jsonl``).

    Attributes
    ----------
    name : COLMAP image name.
    status : "done" or "skipped".
    reason : why the view was skipped (names the file or what was missing).
    image_id : COLMAP image id.
    width, height : undistorted view size, pixels.
    sparse_points : SfM points used as sparse depth (after the holdout, the mask, the
        points behind a surface and the collisions).
    collisions : observations dropped because a nearer one fell in the same pixel.
    behind_surface : 2-image SfM points dropped as lying behind the surface of the points
        around them (``behind_surface_ratio``).
    coverage : share of pixels with depth.
    timings_s : seconds per step (load, sparse, prior, align, refine, write).
    heldout : :class:`HeldoutScore` when tracks were withheld.
    fingerprint : sha256 digests of what the view's depth was computed from (``camera``,
        ``pose``, ``observations``, ``image`` size and modification time, ``png`` scale,
        ``sources`` of the multi-view stage); a resumed run recomputes the view when one
        of them changed.
    multiview : the multi-view stage's account: ``sources`` (image names), ``textured``
        (share of the view with enough texture to match), or ``note`` when it kept the
        input depth (e.g. no usable neighbour).
    sky : share of the view's pixels taken for sky (:mod:`sfm_densify.sky`), which get no
        depth; absent with ``--no-sky-mask``.
    """

    name: str
    status: str
    reason: Optional[str] = None
    image_id: Optional[int] = None
    width: Optional[int] = None
    height: Optional[int] = None
    sparse_points: Optional[int] = None
    collisions: Optional[int] = None
    behind_surface: Optional[int] = None
    coverage: Optional[float] = None
    timings_s: dict = field(default_factory=dict)
    heldout: Optional[HeldoutScore] = None
    fingerprint: Optional[dict] = None
    multiview: Optional[dict] = None
    sky: Optional[float] = None

    @property
    def skipped(self) -> bool:
        return self.status == SKIPPED

    def to_json(self) -> dict:
        d = asdict(self)
        return {k: v for k, v in d.items() if v is not None and v != {}}

    @classmethod
    def from_json(cls, d: dict) -> "ViewRecord":
        """Parse one record; raises TypeError / ValueError naming the wrong field."""
        if not isinstance(d, dict):
            raise TypeError(f"a view record must be an object, got {type(d).__name__}")
        known = {f.name for f in fields(cls)}
        kw = {k: v for k, v in d.items() if k in known}
        if not isinstance(kw.get("name"), str) or kw.get("status") not in (DONE, SKIPPED):
            raise ValueError("a view record needs a string 'name' and a 'status' of done or skipped")
        for k in ("timings_s", "fingerprint", "multiview"):
            if kw.get(k) is not None and not isinstance(kw[k], dict):
                raise TypeError(f"field {k!r} must be an object")
        for k in ("width", "height", "sparse_points", "collisions", "behind_surface", "image_id"):
            if kw.get(k) is not None and (not isinstance(kw[k], int) or isinstance(kw[k], bool)):
                raise TypeError(f"field {k!r} must be an integer")
        if kw.get("heldout") is not None:
            if not isinstance(kw["heldout"], dict):
                raise TypeError("field 'heldout' must be an object")
            kw["heldout"] = HeldoutScore(**{k: v for k, v in kw["heldout"].items()
                                            if k in {f.name for f in fields(HeldoutScore)}})
        return cls(**kw)


def read_view_records(path: Path) -> dict[str, ViewRecord]:
    """The records of ``views.jsonl``, the newest per name; a torn last line is ignored."""
    path = Path(path)
    out: dict[str, ViewRecord] = {}
    if not path.exists():
        return out
    lines = path.read_text().splitlines()
    for k, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            d = json.loads(line)
            rec = ViewRecord.from_json(d)
        except (ValueError, TypeError) as exc:
            if k == len(lines) - 1:
                logger.warning("%s: ignoring a torn last line (%s)", path, exc)
                continue
            raise ValueError(f"{path}, line {k + 1}: not a view record ({exc})") from exc
        out[rec.name] = rec
    return out


def record_line(record: ViewRecord) -> str:
    """One record as a JSON line (no newline)."""
    return json.dumps(record.to_json(), sort_keys=True)


def heldout_totals(records: Iterable[ViewRecord]) -> Optional[dict]:
    """Held-out scores over all views, every observation weighted alike.

    Returns
    -------
    ``{"observations", "predicted", "rel", "delta1"}``, or None without withheld tracks.
    """
    scores = [r.heldout for r in records if r.status == DONE and r.heldout is not None]
    if not scores:
        return None
    n = sum(h.predicted for h in scores)
    out = {"observations": sum(h.observations for h in scores), "predicted": n, "rel": None, "delta1": None}
    if n:
        out["rel"] = sum(h.rel * h.predicted for h in scores if h.predicted) / n
        out["delta1"] = sum(h.delta1 * h.predicted for h in scores if h.predicted) / n
    return out


def depth_totals(records: dict[str, ViewRecord], resumed: set[str], wall_s: float) -> dict:
    """The depth stage's totals (``report.json["depth"]``).

    Returns
    -------
    dict with ``views``, ``done``, ``skipped``, ``resumed`` (counts), ``skipped_views``
    (name -> reason), ``timings_s`` (seconds per step, summed over the views computed in
    this run), ``wall_s``, with withheld tracks ``heldout`` (:func:`heldout_totals`), and
    ``multiview_notes`` (name -> why the multi-view stage kept a view's input depth).
    """
    done = [r for r in records.values() if r.status == DONE]
    stages: dict[str, float] = {}
    for r in done:
        if r.name in resumed:
            continue
        for k, s in r.timings_s.items():
            stages[k] = stages.get(k, 0.0) + s
    out = {"views": len(records), "done": len(done), "skipped": len(records) - len(done),
           "resumed": sum(1 for r in done if r.name in resumed),
           "skipped_views": {r.name: r.reason for r in records.values() if r.status == SKIPPED},
           "timings_s": stages, "wall_s": wall_s}
    held = heldout_totals(records.values())
    if held is not None:
        out["heldout"] = held
    notes = {r.name: r.multiview["note"] for r in records.values()
             if r.multiview is not None and r.multiview.get("note")}
    if notes:
        out["multiview_notes"] = notes
    return out
