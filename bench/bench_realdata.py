"""Real data: presets compared on photos (withheld SfM points) and on RGB-D frames (sensor depth).

Usage::

    python bench/bench_realdata.py [--out runs/realdata] [--presets fast,default]
                                   [--sets lund,kermit,redwood] [--seeds 0,1,2]

* ``../shared/data/photos/{lund,kermit}``: densified from their ``sparse/0`` with 10% of
  the SfM tracks withheld (holdout seeds as given); REL and delta1 at every image that
  observed a withheld track; seconds per view of the whole run. Also per track length
  (REL and, for the tracks of 3 or more images together, delta1: a 2-image track's
  reference is one pair's triangulation, which no other image checks), and (a
  diagnostic; the plain score stays the measure) without the withheld
  observations that lie more than 2x behind the surface of the SfM points around them
  (reflections, mismatches: a depth map holds the visible surface).
* ``../shared/data/rgbd/redwood_open3d``: 5 RGB-D frames with poses (``trajectory.log``,
  camera-to-world) and PrimeSense intrinsics. A COLMAP model is built from the given
  poses: up to 300 SIFT keypoints per frame with the sensor depth become 3D points,
  observed in every other frame where they project onto a sensor depth within 2% (a
  SfM-like sparse input). Each frame is scored against its own sensor depth on the
  pixels more than 3 px from any of its sparse points, and the fused cloud against the
  frames' sensor depth back-projected into the world (F-scores at 1% and 2% of its
  diagonal).

All presets run in the same process, one after the other. Sets that are absent print a
skip line.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def photos(name: str, out: Path, presets: list[str], seeds: list[int]) -> dict:
    import sfm_densify

    root = DATA / "photos" / name
    if not (root / "sparse" / "0").is_dir():
        print(f"skip {name}: {root} is absent")
        return {}
    res = {}
    for preset in presets:
        for seed in seeds:
            t0 = time.perf_counter()
            r = sfm_densify.densify(root / "sparse" / "0", root / "images", out / name / f"{preset}_s{seed}",
                                    preset=preset, holdout_fraction=0.1, holdout_seed=seed, overwrite=True,
                                    progress=False)
            wall = time.perf_counter() - t0
            h = r.report["depth"].get("heldout", {})
            res[(preset, seed)] = dict(rel=h.get("rel"), delta1=h.get("delta1"), n=h.get("predicted"),
                                       s_per_view=wall / max(r.report["depth"]["done"], 1),
                                       fused_points=r.report["fusion"]["fused_points"],
                                       by_track=heldout_by_track_length(root / "sparse" / "0", r.out_dir, seed,
                                                                        float(r.report.get("scale", 1.0))))
    print(f"\n== {name}: 10% of tracks withheld")
    print(f"{'preset':10s} {'seed':>4s} {'REL':>8s} {'delta1':>8s} {'obs':>6s} {'s/view':>7s} {'points':>8s}   "
          + "   ".join(f"REL / obs, tracks {k}" for k in TRACK_BINS)
          + "   REL / delta1 / obs, tracks >=3   REL / delta1 / obs, not behind")
    for (preset, seed), m in res.items():
        print(f"{preset:10s} {seed:4d} {m['rel']:8.4f} {m['delta1']:8.4f} {m['n']:6d} {m['s_per_view']:7.2f} "
              f"{m['fused_points']:8d}   " + "   ".join(
                  f"{m['by_track'][k]['rel']:.4f} / {m['by_track'][k]['n']:4d}" for k in TRACK_BINS)
              + "   {rel:.4f} / {delta1:.4f} / {n:4d}".format(**m["by_track"][">=3"])
              + "   {rel:.4f} / {delta1:.4f} / {n:4d}".format(**m["by_track"]["not behind"]))
    return {f"{p}_s{s}": m for (p, s), m in res.items()}


#: withheld tracks grouped by their length (images observing the point): a point seen in
#: 2 images is triangulated from one pair, and its own depth is the least certain
TRACK_BINS = {"2": (2, 2), "3": (3, 3), ">=4": (4, 10**9)}
#: and all but the 2-image tracks together (key ">=3"), whose references a second pair checks
LONG_TRACKS = (3, 10**9)


def heldout_by_track_length(model_dir: Path, out_dir: Path, seed: int, scale: float) -> dict:
    """REL and delta1 of an output's depth maps at the withheld observations, per track length.

    The pipeline's own ``heldout`` score (10% of tracks, ``seed``; one observation
    weighted as another), over the withheld tracks of each :data:`TRACK_BINS` length, of
    :data:`LONG_TRACKS` (key ``">=3"``), and
    (key ``"not behind"``) over the withheld observations that are not themselves behind
    the surface of the SfM points around them (:func:`sfm_densify.sparse.behind_surface`
    over all the view's points): a depth map holds the visible surface, and such a
    reference (a reflection, a mismatch) lies beyond it. A diagnostic beside the plain
    score, which stays the measure.
    """
    from sfm_densify.pipeline import _heldout_score
    from sfm_densify.report import DONE, ViewRecord, heldout_totals
    from sfm_densify.scene import iter_views, read_reconstruction
    from sfm_densify.sparse import behind_surface, heldout_point_ids, observations
    from sfm_densify.workspace import Workspace

    rec = read_reconstruction(model_dir)
    held = heldout_point_ids(rec.points3D.keys(), 0.1, seed)
    bins = {key: {p for p in held if lo <= rec.points3D[p].track.length() <= hi}
            for key, (lo, hi) in {**TRACK_BINS, ">=3": LONG_TRACKS}.items()}
    records = {key: [] for key in (*bins, "not behind")}
    ws = Workspace(out_dir)
    for view, _, _ in iter_views(rec):
        npy = ws.depth_paths(view.name)[0] if view is not None else None
        if npy is None or not npy.exists():
            continue
        depth = np.load(npy)
        for key, ids in bins.items():
            records[key].append(ViewRecord(name=view.name, status=DONE,
                                           heldout=_heldout_score(rec, view, depth, ids, scale)))
        uv, z, pid, tl, _ = observations(rec, view)
        behind = {int(p) for p in pid[behind_surface(uv, z, tl, float(np.hypot(view.width, view.height)))]}
        records["not behind"].append(ViewRecord(name=view.name, status=DONE,
                                                heldout=_heldout_score(rec, view, depth, held - behind, scale)))
    out = {}
    for key, recs in records.items():
        t = heldout_totals(recs) or {}
        out[key] = dict(rel=t.get("rel") if t.get("rel") is not None else float("nan"),
                        delta1=t.get("delta1") if t.get("delta1") is not None else float("nan"),
                        n=int(t.get("predicted", 0)))
    return out


def redwood_model(out: Path, max_points: int = 300):
    """Write the Redwood frames as a COLMAP project (model from the given poses); returns
    (sparse_dir, image_dir, {name: (sensor depth (m), sparse pixel mask)})."""
    import cv2
    import pycolmap

    from sfm_densify.demo.patterns import keypoints
    from sfm_densify.geometry import project

    root = DATA / "rgbd" / "redwood_open3d" / "RGBD"
    lines = (root / "trajectory.log").read_text().split()
    poses = []
    for k in range(len(lines) // 19):
        M = np.array(lines[k * 19 + 3:(k + 1) * 19], dtype=np.float64).reshape(4, 4)
        poses.append(np.linalg.inv(M)[:3])  # cam_from_world
    names = sorted(p.name for p in (root / "color").glob("*.jpg"))[: len(poses)]
    K = np.array([[525.0, 0, 320.0], [0, 525.0, 240.0], [0, 0, 1]])  # Open3D's cx 319.5 + 0.5 (COLMAP centres)
    depths = {n: cv2.imread(str(root / "depth" / n.replace(".jpg", ".png")), cv2.IMREAD_UNCHANGED) / 1000.0
              for n in names}
    images = {n: cv2.imread(str(root / "color" / n))[..., ::-1] for n in names}
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="PINHOLE", width=640, height=480, params=[525.0, 525.0, 320.0, 240.0])
    cam.camera_id = 1
    rec.add_camera_with_trivial_rig(cam)
    pts2d = {n: [] for n in names}
    tracks = []
    for i, n in enumerate(names):
        sp = keypoints(images[n], depths[n], max_points=max_points)
        ys, xs = np.nonzero(sp > 0)
        z = sp[ys, xs]
        Xc = np.stack([(xs + 0.5 - K[0, 2]) / K[0, 0] * z, (ys + 0.5 - K[1, 2]) / K[1, 1] * z, z], 1)
        P = poses[i]
        Xw = (Xc - P[:, 3]) @ P[:, :3]
        for k in range(len(Xw)):
            obs = [(i, (xs[k] + 0.5, ys[k] + 0.5))]
            for j, m in enumerate(names):
                if j == i:
                    continue
                uv, zj = project(Xw[k:k + 1], K, poses[j])
                u, v = uv[0]
                if zj[0] > 0 and 0 <= u < 640 and 0 <= v < 480:
                    dj = depths[m][int(v), int(u)]
                    if dj > 0 and abs(dj - zj[0]) < 0.02 * dj:
                        obs.append((j, (u, v)))
            tracks.append((Xw[k], obs))
    idx = []
    for X, obs in tracks:
        idx.append([(j, len(pts2d[names[j]])) for j, _ in obs])
        for j, uv in obs:
            pts2d[names[j]].append(uv)
    for i, n in enumerate(names):
        im = pycolmap.Image(name=n, camera_id=1, image_id=i + 1,
                            points2D=pycolmap.Point2DList([pycolmap.Point2D(np.array(uv)) for uv in pts2d[n]]))
        P = poses[i]
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(P[:, :3]), P[:, 3]))
    for (X, _), obs_idx in zip(tracks, idx):
        tr = pycolmap.Track()
        for j, p2 in obs_idx:
            tr.add_element(j + 1, p2)
        rec.add_point3D(X, tr)
    sparse = out / "model"
    sparse.mkdir(parents=True, exist_ok=True)
    rec.write_binary(str(sparse))
    masks = {}
    for n in names:
        m = np.zeros((480, 640), np.uint8)
        for u, v in pts2d[n]:
            m[int(v), int(u)] = 1
        masks[n] = cv2.dilate(m, np.ones((7, 7), np.uint8)) > 0
    return sparse, root / "color", {n: (depths[n], masks[n]) for n in names}


def sensor_cloud(sparse: Path, gt: dict, step: int = 7) -> np.ndarray:
    """(N, 3) world points (m) of the frames' sensor depth, every ``step``-th valid pixel."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(sparse))
    pts = []
    for im in sorted(rec.images.values(), key=lambda im: im.name):
        depth = gt[im.name][0]
        cam = rec.cameras[im.camera_id]
        v, u = np.nonzero(depth > 0)
        z = depth[v, u]
        Xc = np.stack([(u + 0.5 - cam.principal_point_x) / cam.focal_length_x * z,
                       (v + 0.5 - cam.principal_point_y) / cam.focal_length_y * z, z], 1)
        T = np.asarray(im.cam_from_world().matrix())
        pts.append(((Xc - T[:, 3]) @ T[:, :3])[::step])
    return np.concatenate(pts)


def redwood(out: Path, presets: list[str]) -> dict:
    import sfm_densify
    from sfm_densify.demo.evaluate import load_points
    from sfm_densify.metrics import depth_metrics, fscores

    if not (DATA / "rgbd" / "redwood_open3d" / "RGBD" / "trajectory.log").exists():
        print("skip redwood: the data set is absent")
        return {}
    sparse, images, gt = redwood_model(out / "redwood")
    cloud = sensor_cloud(sparse, gt)
    diagonal = float(np.linalg.norm(cloud.max(0) - cloud.min(0)))
    res = {}
    for preset in presets:
        t0 = time.perf_counter()
        r = sfm_densify.densify(sparse, images, out / "redwood" / preset, preset=preset, overwrite=True,
                                progress=False)
        wall = time.perf_counter() - t0
        per = {}
        for n, (depth, near_sparse) in gt.items():
            d = np.load(r.depth_path(n)).astype(np.float64)
            g = np.where(near_sparse, 0, depth)
            per[n] = depth_metrics(d, g)
        res[preset] = dict(rel=float(np.mean([m["rel"] for m in per.values()])),
                           delta1=float(np.mean([m["delta1"] for m in per.values()])),
                           rmse=float(np.mean([m["rmse"] for m in per.values()])),
                           coverage=float(np.mean([m["coverage"] for m in per.values()])),
                           s_per_view=wall / len(gt))
        f1, f2 = fscores(load_points(r.fused_ply), cloud, [0.01 * diagonal, 0.02 * diagonal])
        res[preset].update(fused_p2=f2.precision, fused_r2=f2.recall, fused_f2=f2.fscore, fused_f1=f1.fscore)
    print("\n== redwood (5 RGB-D frames, poses given, ~300 keypoint depths per frame; scored away from them)")
    print(f"fused cloud against the frames' sensor depth back-projected ({len(cloud)} points, diagonal "
          f"{diagonal:.2f} m)")
    print(f"{'preset':10s} {'REL':>8s} {'delta1':>8s} {'RMSE m':>8s} {'cover':>7s} {'s/view':>7s} {'F@1%':>7s} "
          f"{'P@2%':>7s} {'R@2%':>7s} {'F@2%':>7s}")
    for p, m in res.items():
        print(f"{p:10s} {m['rel']:8.4f} {m['delta1']:8.4f} {m['rmse']:8.4f} {m['coverage']:7.3f} {m['s_per_view']:7.2f} "
              f"{m['fused_f1']:7.4f} {m['fused_p2']:7.4f} {m['fused_r2']:7.4f} {m['fused_f2']:7.4f}")
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("runs/realdata"))
    ap.add_argument("--presets", default="fast,default")
    ap.add_argument("--sets", default="lund,kermit,redwood")
    ap.add_argument("--seeds", default="0,1,2")
    args = ap.parse_args(argv)
    presets = [p for p in args.presets.split(",") if p]
    seeds = [int(s) for s in args.seeds.split(",") if s]
    out = {}
    for name in args.sets.split(","):
        if name in ("lund", "kermit"):
            out[name] = photos(name, args.out, presets, seeds)
        elif name == "redwood":
            out[name] = redwood(args.out, presets)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_realdata.json").write_text(json.dumps(out, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
