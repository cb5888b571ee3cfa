"""Where the withheld-track error of a lund output sits.

Usage::

    python bench/bench_lund_errors.py OUT [--seed 0] [--baseline OUT2] [--crops worst.png]

``OUT`` is a finished run of ``../shared/data/photos/lund`` with 10% of the tracks withheld
at ``--seed`` (``python bench/bench_realdata.py --sets lund`` writes them under
``runs/realdata/lund/<preset>_s<seed>``). Prints REL, delta1 and each group's share of the
summed relative error: by track length, by the point's reprojection error, by the fusion
confidence at the observation (``OUT/confidence``), for the observations off by more than a factor 1.25 (delta1 failures), and for the withheld
points whose observations err in opposite directions (too far in one image, too near in
another: a wrong reference, which no depth map can match in both). ``--baseline`` scores
a second output at the same observations. ``--crops PNG`` draws the observations that
add most to the REL sum, one row each: the photo around the point in up to 3 images of
its track (the cross: where each image observed it), then the depth map around it
coloured against the reference (turbo: green at the reference's depth, to dark red at
4x farther, to dark blue at 4x nearer; black: no depth). A reference whose crosses sit on different things
(two of a row of identical dormers) is a mismatched track. Skips when the data set is
absent.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "photos" / "lund"


def withheld_observations(out: Path, seed: int) -> dict:
    """Per withheld observation of the views that ``out`` holds a depth map of: view
    name, pixel (u, v) in the undistorted view, reference depth (output units),
    predicted depth (0 = none), point id, track length, reprojection error (px) and fusion
    confidence (0-255, -1 without the PNG), as arrays."""
    import json

    from sfm_densify.geometry import sample_at
    from sfm_densify.imageio import read_png
    from sfm_densify.scene import iter_views, read_reconstruction
    from sfm_densify.sparse import heldout_point_ids, observations
    from sfm_densify.workspace import Workspace

    if not (out / "report.json").is_file():
        raise SystemExit(f"{out}: no report.json, not a finished output")
    scale = float(json.loads((out / "report.json").read_text()).get("scale", 1.0))
    rec = read_reconstruction(DATA / "sparse" / "0")
    held = heldout_point_ids(rec.points3D.keys(), 0.1, seed)
    ws = Workspace(out)
    cols = {k: [] for k in ("view", "uv", "ref", "pred", "point", "track", "reproj", "confidence")}
    for view, _, _ in iter_views(rec):
        if view is None:
            continue
        npy = ws.depth_paths(view.name)[0]
        if not npy.exists():
            continue
        uv, z, pid, *_ = observations(rec, view, only=held)
        if len(z) == 0:
            continue
        cols["view"].append([view.name] * len(z))
        cols["uv"].append(uv)
        cols["ref"].append(z * scale)
        cols["pred"].append(sample_at(np.load(npy), uv)[0])
        conf = ws.confidence_path(view.name)
        cols["confidence"].append(sample_at(read_png(conf), uv)[0] if conf.exists() else np.full(len(z), -1.0))
        cols["point"].append(pid)
        cols["track"].append([rec.points3D[int(i)].track.length() for i in pid])
        cols["reproj"].append([rec.points3D[int(i)].error for i in pid])
    return {k: np.concatenate(v) if v else np.zeros(0) for k, v in cols.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", type=Path)
    ap.add_argument("--seed", type=int, default=0, help="holdout seed of the run")
    ap.add_argument("--baseline", type=Path, default=None, help="a second output, scored alike")
    ap.add_argument("--crops", type=Path, default=None,
                    help="write a PNG of the observations that add most to the REL sum (see above)")
    ap.add_argument("--crops-count", type=int, default=16, help="rows of --crops (observations)")
    args = ap.parse_args(argv)
    if not (DATA / "sparse" / "0").is_dir():
        print(f"skip: {DATA} is absent (the shared data set is not on this machine)")
        return 0
    o = withheld_observations(args.out, args.seed)
    g, p = o["ref"], o["pred"]
    base = None
    if args.baseline:  # the baseline's prediction at the same (view, point), 0 where it has none
        b = withheld_observations(args.baseline, args.seed)
        at = {(v, int(q)): x for v, q, x in zip(b["view"], b["point"], b["pred"])}
        base = np.array([at.get((v, int(q)), 0.0) for v, q in zip(o["view"], o["point"])])
    ok = p > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(ok, np.abs(p - g) / g, 0.0)
        ratio = np.where(ok, np.maximum(p / g, g / p), 1.0)
        rel_b = np.where(base > 0, np.abs(base - g) / g, 0.0) if base is not None else None
    total = rel[ok].sum()
    print(f"{args.out}: {len(g)} withheld observations, {ok.sum()} with a depth; "
          f"REL {rel[ok].mean():.4f}, delta1 {(ratio[ok] < 1.25).mean():.4f}")
    # a withheld point off by more than 25% too far in one image and too near in another
    far, near = ok & (p > 1.25 * g), ok & (p < g / 1.25)
    both = np.intersect1d(o["point"][far], o["point"][near])
    groups = [(f"track length {name}", (o["track"] >= lo) & (o["track"] <= hi))
              for name, lo, hi in (("2", 2, 2), ("3", 3, 3), ("4-5", 4, 5), ("6+", 6, 10 ** 6))]
    groups += [(f"reprojection {lo}-{hi} px", (o["reproj"] >= lo) & (o["reproj"] < hi))
               for lo, hi in ((0, 0.5), (0.5, 1), (1, 2), (2, 99))]
    # the fusion confidence at the observation (uint8 PNG, 0 = filtered out by fusion)
    groups += [(f"confidence {name}", (o["confidence"] >= lo) & (o["confidence"] <= hi))
               for name, lo, hi in (("0 (not fused)", 0, 0), ("1-127", 1, 127), ("128-255", 128, 255))]
    groups += [("delta1 failures: too far", far), ("delta1 failures: too near", near),
               ("points too far and too near", np.isin(o["point"], both))]
    print(f"{'group':30s} {'obs':>5s} {'share':>6s} {'REL':>7s} {'of REL sum':>10s}"
          + (f" {'baseline REL':>12s}" if base is not None else ""))
    for name, m in groups:
        m = m & ok
        if not m.any():
            continue
        line = f"{name:30s} {m.sum():5d} {m.sum() / ok.sum():6.3f} {rel[m].mean():7.4f} {rel[m].sum() / total:10.3f}"
        if base is not None:
            mb = m & (base > 0)
            line += f" {rel_b[mb].mean() if mb.any() else float('nan'):12.4f}"
        print(line)
    if args.crops:
        order = np.argsort(-rel, kind="stable")[: args.crops_count]
        rows = order[rel[order] > 0]
        if write_crops(args.crops, args.out, o, rows):
            print(f"wrote {args.crops}: the {len(rows)} observations that add most to the REL sum")
        else:
            print(f"{args.crops} not written: no observation with an error")
    return 0


#: crops: half side (px) of each tile, and the tiles' colour scale (a factor 4 from the
#: reference to either end)
CROP_HALF = 100
CROP_RANGE = 4.0


def write_crops(path: Path, out: Path, o: dict, rows) -> bool:
    """A PNG of the withheld observations ``rows`` (indices into ``o``, as
    :func:`withheld_observations` returns), one row of tiles each (see the module
    docstring); written with the project's PNG encoder (safe after ``import pycolmap``).
    The photo tiles are cut from the original images at the track's observations, the
    depth tile from the undistorted view (lund's cameras differ by under 1 px). Returns
    whether a PNG was written."""
    import cv2

    from sfm_densify.imageio import encode_png
    from sfm_densify.scene import read_reconstruction
    from sfm_densify.workspace import Workspace

    rec = read_reconstruction(DATA / "sparse" / "0")
    ws = Workspace(out)
    S = CROP_HALF

    def crop(img, x, y):
        pad = cv2.copyMakeBorder(img, S, S, S, S, cv2.BORDER_CONSTANT)
        c = pad[int(round(y)):int(round(y)) + 2 * S, int(round(x)):int(round(x)) + 2 * S].copy()
        cv2.drawMarker(c, (S, S), (255, 0, 0), cv2.MARKER_CROSS, 14, 2)
        return c

    def label(tile, *texts):
        for k, text in enumerate(texts):
            y = 16 + 18 * k
            cv2.putText(tile, text, (4, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3)
            cv2.putText(tile, text, (4, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 0), 1)
        return tile

    images = {}
    lines = []
    for i in rows:
        pid, name = int(o["point"][i]), str(o["view"][i])
        elements = sorted(rec.points3D[pid].track.elements, key=lambda e: rec.images[e.image_id].name != name)
        tiles = []
        for el in elements[:3]:
            im = rec.images[el.image_id]
            if im.name not in images:
                bgr = cv2.imread(str(DATA / "images" / im.name))
                images[im.name] = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB) if bgr is not None else None
            if images[im.name] is None:
                continue
            x, y = im.points2D[el.point2D_idx].xy
            tiles.append(label(crop(images[im.name], x, y), im.name))
        depth = np.load(ws.depth_paths(name)[0])
        ref, pred = float(o["ref"][i]), float(o["pred"][i])
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.clip(0.5 + 0.5 * np.log(depth / ref) / np.log(CROP_RANGE), 0, 1)
        colour = cv2.applyColorMap((np.nan_to_num(t) * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1].copy()
        colour[~(depth > 0)] = 0
        u, v = o["uv"][i]
        tiles.append(label(crop(colour, u, v), f"{name} point {pid}", f"{int(o['track'][i])} images",
                           f"ref {ref:.2f} pred {pred:.2f}"))
        while len(tiles) < 4:
            tiles.insert(len(tiles) - 1, np.zeros_like(tiles[-1]))
        lines.append(np.hstack(tiles))
    if lines:
        Path(path).write_bytes(encode_png(np.vstack(lines)))
    return bool(lines)


if __name__ == "__main__":
    sys.exit(main())
