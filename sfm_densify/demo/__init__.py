"""The demo and the evaluation: synthetic scenes, the embedded example, sparse patterns, scores.

Nothing in the core of :mod:`sfm_densify` imports this subpackage; the ``example``
command, the benchmarks and the tests do.

* :mod:`.scenes`: procedural textured scenes and an Open3D ray-casting renderer.
* :mod:`.example`: the embedded example (render, real pycolmap SfM, densify, score).
* :mod:`.evaluate`: scores of a densify output against ground truth.
* :mod:`.patterns`: sparse-depth patterns sampled from dense depth (the paper's).
"""
