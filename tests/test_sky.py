"""The sky mask: known answers on drawn images and on a rendered street with sky."""

import json

import numpy as np
import pytest

import sfm_densify
from sfm_densify.demo.scale import ScaleSpec, build_scale_project, scale_poses
from sfm_densify.demo.scenes import Renderer, street_scene
from sfm_densify.sky import SkyParams, sky_mask, world_up

H, W = 120, 160
K = np.array([[150.0, 0, W / 2], [0, 150.0, H / 2], [0, 0, 1]])
UPRIGHT = np.hstack([np.eye(3), np.zeros((3, 1))])  # camera y (down in the image) = world y
UP = np.array([0.0, -1.0, 0.0])


def drawn(top: str = "sky", seed: int = 0):
    """A view whose upper half (above the horizon of UPRIGHT) is ``top`` and whose lower half
    is textured, with SfM points on the lower half only."""
    rng = np.random.default_rng(seed)
    img = rng.integers(40, 220, (H, W, 3)).astype(np.uint8)  # texture everywhere first
    rows = np.linspace(200, 235, H // 2)[:, None]
    if top == "sky":
        img[: H // 2] = np.stack([rows * 0.6, rows * 0.8, rows], -1).astype(np.uint8)[:, :1].repeat(W, 1)
    elif top == "dark":
        img[: H // 2] = 20
    elif top == "wall":  # a white, slightly warm wall: as bright and smooth as the sky, not blue
        img[: H // 2] = np.stack([rows, rows * 0.97, rows * 0.93], -1).astype(np.uint8)[:, :1].repeat(W, 1)
    uv = np.stack([rng.uniform(0, W, 200), rng.uniform(H / 2 + 4, H, 200)], 1)
    return img, uv


def test_smooth_bright_region_above_the_horizon_is_sky():
    img, uv = drawn("sky")
    sky = sky_mask(img, uv, K, UPRIGHT, UP)
    assert not sky[H // 2:].any()  # the textured lower half keeps its depth
    # the upper half is sky, but for the band of cells whose window reaches the texture
    assert sky[: H // 2 - 8].mean() > 0.97


def test_what_the_sky_encloses_without_points_is_sky():
    img, uv = drawn("sky")
    rng = np.random.default_rng(3)
    img[15:35, 60:100] = rng.integers(150, 255, (20, 40, 3))  # a textured cloud in the sky
    assert sky_mask(img, uv, K, UPRIGHT, UP)[15:35, 60:100].all()
    # with SfM points on it, it is an object in front of the sky: it keeps its depth
    lamp = np.stack([rng.uniform(62, 98, 10), rng.uniform(17, 33, 10)], 1)
    sky = sky_mask(img, np.concatenate([uv, lamp]), K, UPRIGHT, UP)
    assert not sky[18:32, 63:97].any()
    assert sky[: H // 2 - 8, :50].mean() > 0.97


def test_rolled_camera_finds_the_sky_at_its_own_up_border():
    img, uv = drawn("sky")
    # rotate the drawing a quarter turn: the sky is now on the image's left
    img_r = np.ascontiguousarray(np.rot90(img, 1))  # (W, H): the top row becomes the left column
    uv_r = np.stack([uv[:, 1], W - uv[:, 0]], 1)
    Kr = np.array([[150.0, 0, H / 2], [0, 150.0, W / 2], [0, 0, 1]])
    # the camera is rolled by 90 degrees about its axis: world up appears towards image -x
    R = np.array([[0.0, 1, 0], [-1, 0, 0], [0, 0, 1]])
    pose = np.hstack([R, np.zeros((3, 1))])
    assert np.allclose(R @ UP, [-1, 0, 0])
    sky = sky_mask(img_r, uv_r, Kr, pose, UP)
    assert not sky[:, H // 2:].any()
    assert sky[:, : H // 2 - 8].mean() > 0.97


@pytest.mark.parametrize("case", ["dark", "wall", "points", "below", "no_up"])
def test_what_is_not_sky(case):
    img, uv = drawn(case if case in ("dark", "wall") else "sky")
    pose, up = UPRIGHT, UP
    if case == "points":  # SfM points in the smooth region: a real, plain surface
        rng = np.random.default_rng(1)
        uv = np.concatenate([uv, np.stack([rng.uniform(0, W, 300), rng.uniform(0, H / 2, 300)], 1)])
    elif case == "below":  # the camera looks down by 40 degrees: the smooth half lies below the horizon
        a = np.radians(40)
        R = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
        pose = np.hstack([R, np.zeros((3, 1))])
        assert (R @ UP)[2] < 0  # up points backwards: the view looks down
    elif case == "no_up":
        up = None
    assert not sky_mask(img, uv, K, pose, up).any()


def test_texture_threshold_decides():
    img, uv = drawn("sky")  # the drawn sky's grey gradient: a 9x9 standard deviation of about 1.1
    assert sky_mask(img, uv, K, UPRIGHT, UP, SkyParams(max_texture=2.5)).any()
    assert not sky_mask(img, uv, K, UPRIGHT, UP, SkyParams(max_texture=0.5)).any()
    # the drawn sky is 0.4 x its brightness bluer than red (80-94 grey levels)
    assert sky_mask(img, uv, K, UPRIGHT, UP, SkyParams(min_blue=75)).any()
    assert not sky_mask(img, uv, K, UPRIGHT, UP, SkyParams(min_blue=100)).any()
    # the white wall meets every other rule: only the colour keeps it
    wall, uv = drawn("wall")
    assert sky_mask(wall, uv, K, UPRIGHT, UP, SkyParams(min_blue=-255)).any()


def test_world_up_from_cameras():
    poses = []
    for yaw in np.radians([0, 60, 150, 240]):
        R = np.array([[np.cos(yaw), 0, -np.sin(yaw)], [0, 1, 0], [np.sin(yaw), 0, np.cos(yaw)]])
        poses.append(np.hstack([R, np.zeros((3, 1))]))
    assert np.allclose(world_up(poses), UP, atol=1e-12)
    # cameras rolled every which way agree on no up direction
    rolled = [np.hstack([np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1]]),
                         np.zeros((3, 1))]) for r in np.radians([0, 90, 180, 270])]
    assert world_up(rolled) is None


def test_world_up_takes_in_portrait_views():
    """A photo set of landscape and portrait views (held on either side) facing every way:
    the portrait views' -y axes are horizontal, yet up is found."""
    rng = np.random.default_rng(0)
    poses = []
    for k in range(20):
        yaw, pitch = rng.uniform(0, 2 * np.pi), rng.uniform(-0.2, 0.2)
        roll = 0.0 if k < 8 else (np.pi / 2 if k % 2 else -np.pi / 2)
        Ry = np.array([[np.cos(yaw), 0, -np.sin(yaw)], [0, 1, 0], [np.sin(yaw), 0, np.cos(yaw)]])
        Rx = np.array([[1, 0, 0], [0, np.cos(pitch), -np.sin(pitch)], [0, np.sin(pitch), np.cos(pitch)]])
        Rz = np.array([[np.cos(roll), -np.sin(roll), 0], [np.sin(roll), np.cos(roll), 0], [0, 0, 1]])
        poses.append(np.hstack([Rz @ Rx @ Ry, np.zeros((3, 1))]))
    plain = np.mean([-T[1, :3] for T in poses], axis=0)
    assert np.linalg.norm(plain) < 0.7  # averaging the -y axes alone would give up
    up = world_up(poses)
    assert up is not None and np.degrees(np.arccos(np.clip(up @ UP, -1, 1))) < 8
    # a nadir flight whose lines alternate in heading has no up
    nadir = [np.hstack([np.diag([s, s, 1.0]) @ np.diag([1, -1.0, -1]), np.zeros((3, 1))]) for s in [1, -1] * 5]
    assert world_up(nadir) is None
    assert world_up([]) is None


def test_sky_mask_checks_its_image():
    with pytest.raises(ValueError, match="uint8"):
        sky_mask(np.zeros((H, W, 3), np.float32), np.zeros((0, 2)), K, UPRIGHT, UP)


@pytest.fixture(scope="module")
def street(tmp_path_factory):
    spec = ScaleSpec(n_views=8, width=160, height=120, points_per_view=150, window=8, forward=True)
    return build_scale_project(tmp_path_factory.mktemp("street"), spec, progress=False), spec


def test_pipeline_gives_the_sky_no_depth(street, tmp_path):
    """Rendered street with sky: the sky (no surface in the ground truth) gets no depth, the
    surfaces keep theirs."""
    project, spec = street
    info = json.loads((project / "scale.json").read_text())
    renderer = Renderer(street_scene(spec.seed, length=info["street_length_m"]))
    f = spec.focal_factor * spec.width
    Kv = np.array([[f, 0, spec.width / 2], [0, f, spec.height / 2], [0, 0, 1]])
    outs = {}
    for on in (True, False):
        outs[on] = tmp_path / f"sky_{on}"
        res = sfm_densify.densify(project / "sparse" / "0", project / "images", outs[on], preset="fast",
                                  sky_mask=on, progress=False)
        assert ("sky" in res.report["depth"]) == on
    import cv2

    # the default preset masks before its multi-view stage, which never gives a masked pixel depth
    default = tmp_path / "sky_default"
    sfm_densify.densify(project / "sparse" / "0", project / "images", default, preset="default", progress=False)
    sky_px = surf_px = sky_kept = surf_lost = 0
    for i, T in enumerate(scale_poses(spec)):
        _, gt = renderer.render(Kv, T, spec.width, spec.height)
        name = f"view_{i:05d}.jpg"
        d_on = np.load(outs[True] / "depth" / f"{name}.npy")
        d_off = np.load(outs[False] / "depth" / f"{name}.npy")
        sky, surf = gt <= 0, gt > 0
        d_default = np.load(default / "depth" / f"{name}.npy")
        # masked (fast's prior reached there, the mask took it): no depth in default either
        assert not np.any((d_default > 0) & (d_on == 0) & (d_off > 0))
        # and its wider reach (--mv-extrapolation) confirms no sky, but at silhouettes (a
        # window on the roof edge: 0-5 pixels per view here, within 2 px of a surface)
        near_surface = cv2.dilate(surf.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        reached_sky = (d_default > 0) & sky & (d_off == 0)
        assert not np.any(reached_sky & ~near_surface) and reached_sky.sum() <= 10
        sky_px += int((sky & (d_off > 0)).sum())
        sky_kept += int((sky & (d_on > 0)).sum())
        surf_px += int((surf & (d_off > 0)).sum())
        surf_lost += int((surf & (d_off > 0) & (d_on == 0)).sum())
    assert sky_px > 0.05 * spec.n_views * spec.width * spec.height  # the prior does span the sky
    assert sky_kept < 0.45 * sky_px  # most of that sky loses its depth (62% at 160x120: 4-pixel cells)
    assert surf_lost < 0.005 * surf_px  # the surfaces keep theirs
    shares = [json.loads(line).get("sky") for line in (outs[True] / "views.jsonl").read_text().splitlines()]
    assert all(s is not None and s > 0.05 for s in shares)
