"""Shared fixtures."""

import pytest


@pytest.fixture(scope="session")
def tiny_example(tmp_path_factory):
    """The embedded example's "tiny" scene (8 views of 320x240 with a real pycolmap SfM),
    built once per test session in a temporary folder: an
    :class:`sfm_densify.demo.example.ExampleScene`."""
    from sfm_densify.demo.example import build_example

    return build_example(tmp_path_factory.mktemp("tiny_example"), scene="tiny", seed=0)
