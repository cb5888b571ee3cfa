"""Speed-and-scale machinery with known answers: the track table against loops over the
tracks, worker processes (order, identity, a dead worker, thread limits), tiled fusion
against one grid, the streamed cloud, and a Dask LocalCluster against the local run."""

import hashlib
from pathlib import Path

import numpy as np
import pycolmap
import pytest

import sfm_densify
from sfm_densify.demo.scale import ScaleSpec, build_scale_project
from sfm_densify.parallel import JobFailed, run_ordered, thread_plan
from sfm_densify.scene import TrackTable, covisibility, scene_depth_statistics

from helpers import workers as hw


@pytest.fixture(scope="module")
def street(tmp_path_factory):
    """A synthetic street project: 12 views of 160x120, its model written from the ground truth."""
    return build_scale_project(tmp_path_factory.mktemp("street"), ScaleSpec(n_views=12, width=160, height=120),
                               progress=False)


def digests(out: Path) -> dict:
    return {str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(out.rglob("*"))
            if p.is_file() and (p.suffix in (".npy", ".ply") or p.parent.name in ("confidence", "photometric"))}


def test_scale_project_observations_reproject(street):
    rec = pycolmap.Reconstruction(str(street / "sparse" / "0"))
    assert rec.num_reg_images() == 12
    errors, per_image = [], []
    for im in rec.images.values():
        T = np.asarray(im.cam_from_world().matrix())
        K = rec.cameras[im.camera_id].calibration_matrix()
        obs = im.get_observation_points2D()
        per_image.append(len(obs))
        for p in obs:
            x = K @ (T[:, :3] @ rec.points3D[p.point3D_id].xyz + T[:, 3])
            errors.append(np.linalg.norm(x[:2] / x[2] - p.xy))
    # 0.5 px Gaussian noise per axis: the error's RMS is 0.5 * sqrt(2)
    assert np.sqrt(np.mean(np.square(errors))) == pytest.approx(0.5 * np.sqrt(2), rel=0.15)
    assert all(pt.track.length() >= 2 for pt in rec.points3D.values())
    assert np.median(per_image) > 100


def test_track_table_matches_loops(street):
    rec = pycolmap.Reconstruction(str(street / "sparse" / "0"))
    ids = sorted(rec.images)
    shared = {}
    for p in rec.points3D.values():
        obs = sorted({el.image_id for el in p.track.elements})
        for a in obs:
            for b in obs:
                if a != b:
                    shared[(a, b)] = shared.get((a, b), 0) + 1
    cov = covisibility(rec, ids, min_shared=1)
    for a in ids:
        expect = sorted(((b, n) for (x, b), n in shared.items() if x == a), key=lambda t: (-t[1], t[0]))
        assert cov[a] == expect
    z = [(rec.points3D[p.point3D_id].xyz @ np.asarray(im.cam_from_world().matrix())[2, :3]
          + np.asarray(im.cam_from_world().matrix())[2, 3]) for im in rec.images.values()
         for p in im.get_observation_points2D()]
    stats = scene_depth_statistics(rec, TrackTable.from_reconstruction(rec))
    assert stats["median_depth"] == pytest.approx(float(np.median(z)), rel=1e-12)
    assert stats["max_depth"] == pytest.approx(float(np.max(z)), rel=1e-12)


def test_thread_plan_never_oversubscribes():
    assert thread_plan(0, 100, cores=2) == (2, 1)
    assert thread_plan(0, 5, cores=2) == (1, 2)  # few views: this process, both cores
    assert thread_plan(4, 2, cores=8) == (2, 4)  # never more workers than views
    for w in range(0, 9):
        n, t = thread_plan(w, 50, cores=8)
        assert n * t <= 8 and t >= 1


def test_workers_keep_order_and_a_dead_worker_is_skipped():
    items = [(True, 1), (True, 2), (False, "resumed"), (True, "die"), (True, 4), (True, 5)]
    out = list(run_ordered(hw.double_or_die, items, setup=hw.no_context, workers=2, threads=1))
    assert [p for p, _ in out] == [1, 2, "resumed", "die", 4, 5]
    assert [r for p, r in out if p not in ("die", "resumed")] == [2, 4, 8, 10]
    failed = dict(out)["die"]
    assert isinstance(failed, JobFailed) and "died twice" in failed.reason


def test_workers_get_their_thread_share():
    out = list(run_ordered(hw.thread_counts, [(True, i) for i in range(4)], setup=hw.no_context, workers=2,
                           threads=1))
    assert all(r == (1, 1, "1") for _, r in out)


def test_workers_give_bit_identical_outputs(street, tmp_path):
    outs = {}
    for w in (1, 2):
        outs[w] = tmp_path / f"w{w}"
        res = sfm_densify.densify(street / "sparse" / "0", street / "images", outs[w], preset="default",
                                  progress=False, workers=w)
        assert res.report["depth"]["done"] == 12
    a, b = digests(outs[1]), digests(outs[2])
    assert len(a) > 30 and a == b


def _faces_by_position(mesh) -> np.ndarray:
    """(F, 9) the triangles as their corners' coordinates, corners and triangles sorted."""
    v, t = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    f = v[t]
    order = np.lexsort((f[:, :, 2], f[:, :, 1], f[:, :, 0]), axis=1)
    rows = np.take_along_axis(f, order[:, :, None], 1).reshape(len(f), 9)
    return rows[np.lexsort(rows.T[::-1])]


def test_tiled_fusion_equals_one_grid(tiny_example, tmp_path):
    import open3d as o3d
    from scipy.spatial import cKDTree

    one = tmp_path / "one"
    res = sfm_densify.densify(tiny_example.sparse_dir, tiny_example.image_dir, one, preset="fast", progress=False)
    assert res.report["fusion"]["tiles"] == 1 and not res.report["fusion"]["points_streamed"]
    voxel = res.report["fusion"]["params"]["voxel_size"]
    outs = {}
    for mesh in (True, False):
        out = tmp_path / f"tiled_{mesh}"
        res = sfm_densify.densify(tiny_example.sparse_dir, tiny_example.image_dir, out, preset="fast",
                                  progress=False, tile_size=32, mesh=mesh)
        assert res.report["fusion"]["tiles"] > 4 and res.report["fusion"]["points_streamed"]
        outs[mesh] = out
    a = np.asarray(o3d.io.read_point_cloud(str(one / "fused.ply")).points)
    for mesh, out in outs.items():
        b = np.asarray(o3d.io.read_point_cloud(str(out / "fused.ply")).points)
        precision = np.mean(cKDTree(a).query(b)[0] <= voxel)
        recall = np.mean(cKDTree(b).query(a)[0] <= voxel)
        assert 2 * precision * recall / (precision + recall) >= 0.99
        # stronger: the tiles hold exactly the one grid's points (in tile order)
        assert len(a) == len(b) and np.array_equal(a[np.lexsort(a.T[::-1])], b[np.lexsort(b.T[::-1])])
    # and the streamed, welded mesh has exactly the one grid's triangles
    m1 = o3d.io.read_triangle_mesh(str(one / "mesh.ply"))
    m2 = o3d.io.read_triangle_mesh(str(outs[True] / "mesh.ply"))
    assert len(m1.triangles) == len(m2.triangles) > 10000
    assert np.array_equal(_faces_by_position(m1), _faces_by_position(m2))


def test_worker_contexts_are_released_before_the_workers_exit(capfd):
    """A worker's context (a tile worker's reused grid) is released before its process
    ends: Open3D reports memory still held at exit as leaks on stderr."""
    from sfm_densify.parallel import run_ordered

    out = [r for _, r in run_ordered(hw.grid_capacity, [(True, j) for j in range(4)], setup=hw.grid_context,
                                     workers=2)]
    assert out == [64, 65, 66, 67]
    captured = capfd.readouterr()
    assert "Memory Statistics" not in captured.out + captured.err


def test_tile_assembler_in_memory_equals_one_grid(tiny_example, tmp_path, capfd):
    """fuse_views without a sink welds the tiles in memory: the one grid's mesh, colours
    included, byte for byte; the tile workers leave nothing on stderr."""
    import sfm_densify.fusion as F

    from sfm_densify.export import mesh_ply

    one = tmp_path / "one"
    sfm_densify.densify(tiny_example.sparse_dir, tiny_example.image_dir, one, preset="fast", progress=False)
    import json

    cams = json.loads((one / "cameras.json").read_text())
    p = json.loads((one / "report.json").read_text())["fusion"]["params"]
    params = F.FusionParams(voxel_size=p["voxel_size"], depth_max=p["depth_max"])
    views = [F.FusionView(n, np.array(c["K"]), np.array(c["cam_from_world"])) for n, c in cams.items()]
    from sfm_densify.imageio import read_rgb

    kw = dict(load_depth=lambda n: np.load(one / "depth" / f"{n}.npy"),
              load_color=lambda n: read_rgb(tiny_example.image_dir / n), neighbours={}, progress=False)
    grid = F.fuse_views(views, params, **kw)
    capfd.readouterr()
    tiled = F.fuse_views(views, params, tile_voxels=32, scratch_dir=tmp_path / "scratch", workers=2, **kw)
    assert tiled.tiles > 4 and grid.tiles == 1
    assert grid.mesh.has_vertex_colors() and np.asarray(grid.mesh.vertex_colors).std() > 0.05
    assert mesh_ply(grid.mesh) == mesh_ply(tiled.mesh)
    captured = capfd.readouterr()
    assert "Memory Statistics" not in captured.out + captured.err


def test_dask_cluster_equals_local_run(street, tmp_path):
    distributed = pytest.importorskip("distributed")
    local = tmp_path / "local"
    sfm_densify.densify(street / "sparse" / "0", street / "images", local, preset="fast", progress=False,
                        tile_size=32, workers=1)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cl, \
            distributed.Client(cl) as client:
        res = sfm_densify.densify(street / "sparse" / "0", street / "images", tmp_path / "dask", preset="fast",
                                  progress=False, tile_size=32, client=client)
    assert res.report["fusion"]["tiles"] > 1
    a, b = digests(local), digests(tmp_path / "dask")
    assert len(a) > 20 and a == b


def test_streamed_cloud_reads_back_in_chunks(tmp_path):
    """The preview's reader of a streamed cloud: every k-th point, or only the points a
    camera sees, whatever the chunking; values as written."""
    from sfm_densify.export import PlyStreamWriter, read_ply_vertices

    rng = np.random.default_rng(0)
    v, c = rng.random((50_001, 3)), rng.random((50_001, 3))
    w = PlyStreamWriter(tmp_path / "fused.ply", origin=(1.0, 2.0, 3.0))
    for part in np.array_split(np.arange(len(v)), 7):
        w.add_vertices(v[part], v[part], c[part])
    staged = w.finish()
    staged[tmp_path / "fused.ply"].rename(tmp_path / "fused.ply")
    assert not list(tmp_path.glob("*.vertices")) and not list(tmp_path.glob("*.faces"))
    full, colors = read_ply_vertices(tmp_path / "fused.ply")
    assert np.allclose(full, (v + [1, 2, 3]).astype(np.float32), atol=1e-6)
    assert np.allclose(colors, np.round(c * 255) / 255)
    sub, _ = read_ply_vertices(tmp_path / "fused.ply", max_points=1000)
    assert len(sub) <= 1000 and np.array_equal(sub, full[:: int(np.ceil(len(v) / 1000))])
    seen, _ = read_ply_vertices(tmp_path / "fused.ply", max_points=10_000, keep=lambda p: p[:, 0] < 1.25)
    assert 0 < len(seen) <= 10_000 and np.all(seen[:, 0] < 1.25)


def test_a_failing_worker_setup_is_an_error_not_skipped_views():
    import os

    import __main__

    before = (os.environ.get("OMP_NUM_THREADS"), getattr(__main__, "__file__", None))
    runner = run_ordered(hw.double_or_die, [(True, 1), (True, 2)], setup=hw.failing_setup, workers=2, threads=1)
    with pytest.raises(RuntimeError, match="cannot load the model"):
        list(runner)
    runner.close()
    # the thread variables and the caller's __main__ are as they were
    assert (os.environ.get("OMP_NUM_THREADS"), getattr(__main__, "__file__", None)) == before


def test_sources_of_views_that_share_no_point(street):
    from sfm_densify.multiview import select_sources

    rec = pycolmap.Reconstruction(str(street / "sparse" / "0"))
    first, last = min(rec.images), max(rec.images)  # 12 views apart: no shared point
    assert select_sources(rec, [first], 4, candidates=[last]) == {first: []}
    assert select_sources(rec, [first], 4, candidates=[first]) == {first: []}
