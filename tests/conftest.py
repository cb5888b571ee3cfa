"""Shared fixtures."""

import pytest


@pytest.fixture(scope="session")
def tiny_example(tmp_path_factory):
    """The embedded example's "tiny" preset (8 views of 320x240 with a real pycolmap SfM),
    built once per test session in a temporary folder: an
    :class:`sfm_densify.example.ExampleScene`."""
    from sfm_densify.example import build_example

    return build_example(tmp_path_factory.mktemp("tiny_example"), preset="tiny", seed=0)
