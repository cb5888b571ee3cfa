"""Training frames for LDCM-small, generated offline and deterministically (numpy only).

:func:`generate` renders views of the demo generator's scenes (rooms, rooms with weak
texture, objects, streets with sky; seeds from :data:`TRAIN_SEED_MIN` up, never the
evaluation seeds 0-99) with random poses, intrinsics, image sizes (320x240 to
1024x768), light and exposure; draws a sparse input of a random kind on the whole frame
(noisy random points, SIFT/ORB keypoints, LiDAR-like lines, clusters; 50 to 5000 points
on a 640x480 frame, scaled with the area; relative noise and outliers), or takes the real
SfM points of a pycolmap run for the scenes chosen for SfM; computes the pipeline's own
coarse depth (embedded planar prior + Poisson alignment) on the whole frame; and crops a
window of :attr:`DataConfig.crop` pixels. Shards of ``.npz`` files go to ``OUT/``, with
``OUT/data.json`` (the config and the counts). An interrupted run resumes at the first
missing shard.

:class:`FrameSet` loads the shards and draws augmented batches (colour jitter, blur,
JPEG re-encoding, horizontal flips) deterministically from a seed and a step.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from ..demo.example import SCENES, TRAIN_SEED_MIN, camera_poses
from ..demo.patterns import keypoints, lidar_lines, random_points

logger = logging.getLogger(__name__)

#: scene kinds of the generator and the example spec whose camera layout each starts from
KIND_SPECS = {"room": "standard", "weak_room": "weak_room", "object": "object", "street": "street"}


@dataclass(frozen=True)
class DataConfig:
    """What :func:`generate` makes.

    Attributes
    ----------
    scenes : number of training scenes (seeds ``seed`` .. ``seed + scenes - 1``), kinds in turn.
    val_scenes : further scenes (the next seeds) kept for validation.
    views_per_scene : rendered views per scene (one crop each).
    sfm_every : every n-th scene gets a real pycolmap SfM (24 views of 640x480) and its
        views use the SfM points as sparse input (0: none).
    crop : (height, width) of the stored windows, pixels (multiples of 32).
    sizes : rendered (height, width) choices, pixels.
    margin : pixels around the crop that are rendered too (context for the sparse
        keypoints and the coarse depth).
    seed : first scene seed (>= :data:`TRAIN_SEED_MIN`).
    shard : frames per ``.npz`` file.
    """

    scenes: int = 96
    val_scenes: int = 4
    views_per_scene: int = 24
    sfm_every: int = 16
    crop: tuple = (224, 320)
    sizes: tuple = ((240, 320), (480, 640), (600, 800), (768, 1024))
    margin: int = 48
    seed: int = TRAIN_SEED_MIN
    shard: int = 48

    def __post_init__(self):
        if self.seed < TRAIN_SEED_MIN:
            raise ValueError(f"training seeds start at {TRAIN_SEED_MIN} (0-99 are evaluation scenes), "
                             f"got {self.seed}")
        if any(c % 32 for c in self.crop):
            raise ValueError(f"crop sides must be multiples of 32, got {self.crop}")

    def to_dict(self) -> dict:
        return {k: [list(x) for x in v] if k == "sizes" else (list(v) if isinstance(v, tuple) else v)
                for k, v in asdict(self).items()}


def scene_kind(index: int) -> str:
    """The kind of training scene ``index`` (kinds in turn)."""
    return list(KIND_SPECS)[index % len(KIND_SPECS)]


# ----------------------------------------------------------------------------- sparse inputs


def clusters(depth: np.ndarray, count: int, *, n_clusters: int, spread: float, rng) -> np.ndarray:
    """``count`` points in ``n_clusters`` Gaussian blobs (sigma = ``spread`` x the image
    diagonal) of the valid pixels of ``depth``; (H, W) float32, 0 = none."""
    H, W = depth.shape
    valid = np.isfinite(depth) & (depth > 0)
    out = np.zeros((H, W), np.float32)
    ys_v, xs_v = np.nonzero(valid)
    if len(ys_v) == 0:
        return out
    centres = rng.integers(0, len(ys_v), n_clusters)
    sigma = spread * np.hypot(H, W)
    per = max(1, count // n_clusters)
    for c in centres:
        ys = np.clip(np.round(ys_v[c] + rng.normal(0, sigma, per)), 0, H - 1).astype(int)
        xs = np.clip(np.round(xs_v[c] + rng.normal(0, sigma, per)), 0, W - 1).astype(int)
        ok = valid[ys, xs]
        out[ys[ok], xs[ok]] = depth[ys[ok], xs[ok]]
    return out


def draw_sparse(image: Optional[np.ndarray], depth: np.ndarray, K: np.ndarray, rng: np.random.Generator,
                kind: Optional[str] = None) -> tuple:
    """A sparse input of a random kind for one frame; returns ((H, W) float32, name).

    The point count is log-uniform in 50-5000 for a 640x480 frame, scaled with the
    frame's area; relative Gaussian noise of 0-2% and 0-3% outliers (depth x 0.6-1.6).
    ``kind`` (random, keypoints, lidar, clusters) is drawn when not given; keypoints
    need the image.
    """
    H, W = depth.shape
    area = H * W / (640.0 * 480.0)
    count = max(8, int(round(np.exp(rng.uniform(np.log(50), np.log(5000))) * area)))
    noise = float(rng.choice([0.0, 0.0, 0.005, 0.01, 0.02]))
    if kind is None:
        kind = str(rng.choice(["random", "random", "keypoints", "lidar", "clusters"]))
    seed = int(rng.integers(1 << 31))
    if kind == "random":
        s = random_points(depth, count=count, noise=noise, seed=seed)
        name = f"random:{count}"
    elif kind == "keypoints":
        det = str(rng.choice(["sift", "orb"]))
        s = keypoints(image, depth, detector=det, max_points=count, noise=noise, seed=seed)
        name = f"{det}:{count}"
    elif kind == "lidar":
        lines = int(rng.choice([8, 16, 32, 64]))
        s = lidar_lines(depth, lines, K=K, noise=noise, seed=seed)
        name = f"lidar:{lines}"
    else:
        n_c = int(rng.integers(3, 12))
        s = clusters(depth, count, n_clusters=n_c, spread=float(rng.uniform(0.01, 0.05)), rng=rng)
        if noise:
            m = s > 0
            s[m] *= (1 + noise * np.clip(rng.standard_normal(int(m.sum())), -3, 3)).astype(np.float32)
        name = f"clusters:{n_c}x{count}"
    outlier_share = float(rng.choice([0.0, 0.0, 0.01, 0.03]))
    m = np.flatnonzero(s > 0)
    if outlier_share and len(m):
        pick = rng.choice(m, size=max(1, int(outlier_share * len(m))), replace=False)
        s.ravel()[pick] *= rng.uniform(0.6, 1.6, len(pick)).astype(np.float32)
        name += f"+{outlier_share:.0%}out"
    return s.astype(np.float32), name


def coarse_depth(image: np.ndarray, sparse: np.ndarray) -> np.ndarray:
    """The pipeline's coarse depth for a frame: embedded planar prior + Poisson alignment
    (as :func:`sfm_densify.pipeline.densify_view` makes it with the default preset: the
    prior's plain linear interpolation, as the shipped LDCM-small was trained; its reach
    beyond the SfM points is ``--planar-extrapolation``'s 3%, where the default preset's
    multi-view stage now has the prior reach 15%, ``--mv-extrapolation``)."""
    from ..align import poisson_align
    from ..priors import PlanarPrior, relative_depth_from_prior

    prior = PlanarPrior(edge_softness=0.0).predict(image, sparse)
    weights = (sparse > 0).astype(np.float32)
    rel, valid = relative_depth_from_prior(prior, sparse, weights)
    return poisson_align(rel, sparse, weights=weights, valid=valid).astype(np.float32)


# ----------------------------------------------------------------------------- rendering


def _random_view(kind: str, scene_seed: int, k: int, rng: np.random.Generator, sizes) -> tuple:
    """(K, cam_from_world, (h, w), Lighting) of one random training view."""
    from ..demo.scenes import LIGHT, Lighting, look_at

    spec = SCENES[KIND_SPECS[kind]]
    base = camera_poses(spec, seed=scene_seed)[k % spec.n_views]
    R, t = base[:, :3], base[:, 3]
    centre = -R.T @ t + rng.normal(0, 0.25, 3) * [1, 1, 0.6]
    forward = R[2] + rng.normal(0, 0.15, 3)
    target = centre + 4.0 * forward / np.linalg.norm(forward)
    pose = look_at(centre, target)
    h, w = sizes[int(rng.integers(len(sizes)))]
    f = w * rng.uniform(0.6, 1.2)
    K = np.array([[f, 0, w / 2 + rng.uniform(-0.02, 0.02) * w], [0, f, h / 2 + rng.uniform(-0.02, 0.02) * h],
                  [0, 0, 1.0]])
    d = np.asarray(LIGHT) / np.linalg.norm(LIGHT) + rng.normal(0, 0.3, 3)
    light = Lighting(direction=tuple(d / np.linalg.norm(d)), exposure=float(rng.uniform(0.75, 1.25)),
                     ambient=float(rng.uniform(0.4, 0.7)), diffuse=float(rng.uniform(0.3, 0.6)))
    return K, pose, (h, w), light


def _pick_window(valid: np.ndarray, crop: tuple, rng: np.random.Generator, tries: int = 20):
    """(y, x) of a random ``crop`` window with at least 30% valid ground truth, or None."""
    H, W = valid.shape
    ch, cw = crop
    if H < ch or W < cw:
        return None
    for _ in range(tries):
        y, x = int(rng.integers(0, H - ch + 1)), int(rng.integers(0, W - cw + 1))
        if valid[y:y + ch, x:x + cw].mean() >= 0.3:
            return y, x
    return None


def _crop(frame: dict, y: int, x: int, crop: tuple) -> Optional[dict]:
    """The ``crop`` window at (y, x) of a frame, or None without enough coarse depth and
    sparse points in it."""
    ch, cw = crop
    win = (slice(y, y + ch), slice(x, x + cw))
    gt, coarse, sparse = frame["gt"][win], frame["coarse"][win], frame["sparse"][win]
    if (gt > 0).mean() < 0.3 or (coarse > 0).mean() < 0.3 or (sparse > 0).sum() < 5:
        return None
    K = np.array(frame["K"], np.float64)
    K[0, 2] -= x
    K[1, 2] -= y
    return dict(image=frame["image"][win], gt=gt, sparse=sparse, coarse=coarse, K=K.astype(np.float32))


def _render_view(renderer, kind: str, scene_seed: int, k: int, cfg: "DataConfig", rng) -> Optional[dict]:
    """One rendered training crop. Only a context window around the crop (``margin``
    pixels each side) is shaded: the sparse input is drawn on the whole frame's depth
    (keypoints on the context window's image), and the coarse depth is computed on the
    context window, which is what the crop's pixels depend on."""
    K, pose, (h, w), light = _random_view(kind, scene_seed, k, rng, cfg.sizes)
    depth = renderer.cast(K, pose, w, h, np.array([[0.5, 0.5]]))["depth"][0]
    depth = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
    pos = _pick_window(depth > 0, cfg.crop, rng)
    if pos is None:
        return None
    ch, cw = cfg.crop
    y0, x0 = max(0, pos[0] - cfg.margin), max(0, pos[1] - cfg.margin)
    y1, x1 = min(h, pos[0] + ch + cfg.margin), min(w, pos[1] + cw + cfg.margin)
    Kc = K.copy()
    Kc[0, 2] -= x0
    Kc[1, 2] -= y0
    image, gt = renderer.render(Kc, pose, x1 - x0, y1 - y0, supersample=2, lighting=light)
    kind_sparse = str(rng.choice(["random", "random", "keypoints", "lidar", "clusters"]))
    if kind_sparse == "keypoints":
        sparse, pattern = draw_sparse(image, gt, Kc, rng, kind=kind_sparse)
    else:
        full, pattern = draw_sparse(None, depth, K, rng, kind=kind_sparse)
        sparse = full[y0:y1, x0:x1]
    if (sparse > 0).sum() < 8:
        return None
    frame = dict(image=image, gt=gt, sparse=sparse, K=Kc, coarse=coarse_depth(image, sparse))
    c = _crop(frame, pos[0] - y0, pos[1] - x0, cfg.crop)
    return None if c is None else {**c, "pattern": pattern}


def render_frame(kind: str, scene_seed: int, view: int, cfg: DataConfig, rng: np.random.Generator) -> Optional[dict]:
    """One frame as the training data holds it, for any scene seed (evaluation seeds 0-99
    included): dict with image (h, w, 3) uint8, gt, sparse, coarse (h, w) float32 depth in
    scene units (0 = none), K (3, 3) and the sparse pattern's name; None when the drawn
    view sees too little."""
    from ..demo.scenes import Renderer, make_scene

    return _render_view(Renderer(make_scene(kind, scene_seed)), kind, scene_seed, view, cfg, rng)


def _sfm_frames(kind: str, scene_seed: int, work: Path) -> list[dict]:
    """Frames of a generated scene with a real pycolmap SfM: the image's own SfM points as
    sparse depth, ground truth brought to SfM units by the median ratio at those points."""
    from ..demo.example import build_example
    from ..scene import iter_views, load_view_image
    from ..sparse import sparse_depth_for_view

    sc = build_example(work, scene=KIND_SPECS[kind], seed=scene_seed, overwrite=True)
    rec = sc.load_reconstruction()
    frames = []
    for view, name, _ in iter_views(rec):
        if view is None:
            continue
        gt = sc.gt_depth(view.name)
        sparse = sparse_depth_for_view(rec, view).depth
        m = (sparse > 0) & (gt > 0)
        if m.sum() < 20:
            continue
        ratio = float(np.median(sparse[m] / gt[m]))  # SfM units per metre
        image = load_view_image(view, sc.image_dir)
        frames.append(dict(image=image, gt=(gt * ratio).astype(np.float32), sparse=sparse.astype(np.float32),
                           K=np.asarray(view.K, np.float64), pattern="sfm"))
    return frames


def _scene_frames(index: int, cfg: DataConfig, work: Path) -> list[dict]:
    """The stored crops of training scene ``index`` (deterministic in the config)."""
    from ..demo.scenes import Renderer, make_scene

    kind = scene_kind(index)
    scene_seed = cfg.seed + index
    rng = np.random.default_rng([cfg.seed, index])
    if cfg.sfm_every and index % cfg.sfm_every == cfg.sfm_every - 1:
        try:
            frames = _sfm_frames(kind, scene_seed, work / f"sfm_{index}")
        except RuntimeError as exc:  # no layout, or SfM registered too few images: drawn patterns
            logger.warning("scene %d (%s): %s; using drawn patterns", index, kind, exc)
            frames = []
        out = []
        for fr in frames[: cfg.views_per_scene]:
            fr["coarse"] = coarse_depth(fr["image"], fr["sparse"])
            pos = _pick_window(fr["gt"] > 0, cfg.crop, rng)
            c = None if pos is None else _crop(fr, pos[0], pos[1], cfg.crop)
            if c is not None:
                out.append({**c, "pattern": "sfm", "kind": kind, "scene_seed": scene_seed})
        if out:
            return out
    try:
        renderer = Renderer(make_scene(kind, scene_seed))
    except RuntimeError as exc:  # the generator could not lay this seed out: the scene is left out
        logger.warning("scene %d (%s, seed %d) left out: %s", index, kind, scene_seed, exc)
        return []
    out = []
    for k in range(cfg.views_per_scene):
        c = _render_view(renderer, kind, scene_seed, k, cfg, rng)
        if c is not None:
            out.append({**c, "kind": kind, "scene_seed": scene_seed})
    return out


def _write_shard(path: Path, frames: list[dict]) -> None:
    arrays = {k: np.stack([f[k] for f in frames]) for k in ("image", "gt", "sparse", "coarse", "K")}
    meta = [{k: f[k] for k in ("pattern", "kind", "scene_seed")} for f in frames]
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, meta=np.array(json.dumps(meta)), **arrays)
    tmp.replace(path)


def generate(out_dir: Path | str, cfg: DataConfig = DataConfig(), *, progress: bool = True) -> dict:
    """Write the training and validation frames to ``out_dir`` (see the module docstring).

    Returns the summary written to ``out_dir/data.json``: the config, frames per split,
    pattern counts and the wall time.
    """
    from tqdm import tqdm

    out = Path(out_dir)
    (out / "train").mkdir(parents=True, exist_ok=True)
    (out / "val").mkdir(parents=True, exist_ok=True)
    work = out / "work"
    t0 = time.perf_counter()
    counts = {"train": 0, "val": 0}
    # scenes are grouped into shards of whole scenes, so a shard is a function of its scenes only
    per_shard = max(1, cfg.shard // cfg.views_per_scene)
    jobs = []
    for split, first, n in (("train", 0, cfg.scenes), ("val", cfg.scenes, cfg.val_scenes)):
        for s0 in range(first, first + n, per_shard):
            jobs.append((split, list(range(s0, min(s0 + per_shard, first + n)))))
    for split, scenes in tqdm(jobs, desc="training data", unit="shard", disable=not progress):
        path = out / split / f"scenes_{scenes[0]:04d}_{scenes[-1]:04d}.npz"
        if path.exists():
            with np.load(path) as z:
                counts[split] += len(z["gt"])
            continue
        frames = [f for s in scenes for f in _scene_frames(s, cfg, work)]
        if frames:
            _write_shard(path, frames)
            counts[split] += len(frames)
    summary = {"config": cfg.to_dict(), "frames": counts, "wall_s": time.perf_counter() - t0}
    (out / "data.json").write_text(json.dumps(summary, indent=1))
    return summary


# ----------------------------------------------------------------------------- loading


def rays_from_K(K: np.ndarray, h: int, w: int) -> np.ndarray:
    """(2, h, w) float32 rays (x/z, y/z) of the pixel centres (COLMAP convention)."""
    xs = (np.arange(w) + 0.5 - K[0, 2]) / K[0, 0]
    ys = (np.arange(h) + 0.5 - K[1, 2]) / K[1, 1]
    return np.stack([np.broadcast_to(xs[None, :], (h, w)), np.broadcast_to(ys[:, None], (h, w))]).astype(np.float32)


def augment_image(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Colour jitter (brightness, contrast, saturation, channel gains), Gaussian blur
    (p = 0.2) and JPEG re-encoding (p = 0.3, quality 30-90) of an (H, W, 3) uint8 RGB."""
    import cv2

    x = image.astype(np.float32)
    grey = x.mean(2, keepdims=True)
    x = grey + (x - grey) * rng.uniform(0.6, 1.4)  # saturation
    x = (x - x.mean()) * rng.uniform(0.7, 1.3) + x.mean()  # contrast
    x = x * rng.uniform(0.7, 1.3) * rng.uniform(0.9, 1.1, 3)  # brightness, channel gains
    x = np.clip(x, 0, 255).astype(np.uint8)
    if rng.random() < 0.2:
        x = cv2.GaussianBlur(x, (0, 0), float(rng.uniform(0.5, 1.5)))
    if rng.random() < 0.3:
        ok, buf = cv2.imencode(".jpg", x[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(30, 91))])
        if ok:
            x = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1]
    return np.ascontiguousarray(x)


class FrameSet:
    """The frames of one split in memory, with deterministic augmented batches."""

    def __init__(self, root: Path | str, split: str = "train"):
        files = sorted((Path(root) / split).glob("*.npz"))
        if not files:
            raise FileNotFoundError(f"{Path(root) / split}: no training shards (run `python -m "
                                    "sfm_densify.train data` first)")
        parts = {k: [] for k in ("image", "gt", "sparse", "coarse", "K")}
        self.meta = []
        for f in files:
            with np.load(f) as z:
                for k in parts:
                    parts[k].append(z[k])
                self.meta += json.loads(str(z["meta"]))
        self.arrays = {k: np.concatenate(v) for k, v in parts.items()}
        self.files = [f.name for f in files]

    def __len__(self) -> int:
        return len(self.arrays["gt"])

    def batch(self, indices, rng: Optional[np.random.Generator] = None, crop: Optional[tuple] = None) -> dict:
        """Arrays for the network: image (N, 3, h, w) in [0, 1], sparse_depth, sparse_mask,
        coarse_depth, gt_depth (N, 1, h, w), gt_rays (N, 2, h, w), depth_scale (N,).
        With ``rng``: augmented (colour, blur, JPEG, horizontal flip) and, with ``crop`` =
        (h, w), a random window of that size of each stored frame."""
        from ..models.processing import sparse_median

        out = {k: [] for k in ("image", "sparse_depth", "sparse_mask", "coarse_depth", "gt_depth", "gt_rays",
                               "depth_scale")}
        for i in indices:
            img, gt = self.arrays["image"][i], self.arrays["gt"][i]
            sp, co, K = self.arrays["sparse"][i], self.arrays["coarse"][i], self.arrays["K"][i].astype(np.float64)
            fits = crop is not None and crop[0] <= gt.shape[0] and crop[1] <= gt.shape[1]
            if rng is not None and fits and tuple(crop) != gt.shape:
                y = int(rng.integers(0, gt.shape[0] - crop[0] + 1))
                x = int(rng.integers(0, gt.shape[1] - crop[1] + 1))
                win = (slice(y, y + crop[0]), slice(x, x + crop[1]))
                img, gt, sp, co = img[win], gt[win], sp[win], co[win]
                K = K.copy()
                K[0, 2] -= x
                K[1, 2] -= y
            h, w = gt.shape
            if rng is not None:
                img = augment_image(img, rng)
                if rng.random() < 0.5:
                    img, gt, sp, co = img[:, ::-1], gt[:, ::-1], sp[:, ::-1], co[:, ::-1]
                    K = K.copy()
                    K[0, 2] = w - K[0, 2]
            out["image"].append(np.ascontiguousarray(img.transpose(2, 0, 1), dtype=np.float32) / 255.0)
            out["sparse_depth"].append(np.ascontiguousarray(sp)[None])
            out["sparse_mask"].append((np.ascontiguousarray(sp) > 0)[None].astype(np.float32))
            out["coarse_depth"].append(np.ascontiguousarray(co)[None])
            out["gt_depth"].append(np.ascontiguousarray(gt)[None])
            out["gt_rays"].append(rays_from_K(K, h, w))
            out["depth_scale"].append(np.float32(sparse_median(np.ascontiguousarray(sp))))
        return {k: np.stack(v).astype(np.float32) for k, v in out.items()}
