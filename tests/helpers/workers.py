"""Job functions for the worker-process tests (importable by spawned workers)."""

import os


def no_context():
    return None


def double_or_die(ctx, job):
    """2 * job; the job "die" kills its worker process (as a crash in native code would)."""
    if job == "die":
        os._exit(3)
    return 2 * job


def thread_counts(ctx, job):
    """The numba and OpenCV thread counts and the thread variables this worker runs with."""
    import cv2
    import numba

    return numba.get_num_threads(), cv2.getNumThreads(), os.environ.get("OMP_NUM_THREADS")


def failing_setup():
    """A worker setup that fails (as a model that cannot load would)."""
    raise RuntimeError("cannot load the model")


def grid_context():
    """A worker context holding an Open3D grid (as a tile worker's reused grid)."""
    from sfm_densify.fusion import FusionParams, TSDFFusion

    return TSDFFusion(FusionParams(voxel_size=0.01), device="cpu", block_count=64)


def grid_capacity(ctx, job):
    return ctx.capacity + job
