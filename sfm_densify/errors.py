"""The exceptions sfm-densify raises on purpose.

Every error that a user can cause (a bad file, a bad option, a model that does not
fit) is an :class:`SfmDensifyError` whose message names the file, image or option
and what is wrong with it. The command line turns exactly these into one-line
messages (exit status 1, or 4 for :class:`EmptyResultError`); any other exception is
a bug and keeps its traceback.

The subclasses also derive from the built-in exception that describes them best
(``ValueError``, ``FileNotFoundError``, ``RuntimeError``), so code that caught those
before keeps working.
"""

from __future__ import annotations


class SfmDensifyError(Exception):
    """Base class of every error sfm-densify raises on purpose."""


class ConfigError(SfmDensifyError, ValueError):
    """An unknown option, or an option value outside its documented range."""


class SceneError(SfmDensifyError, ValueError):
    """The input reconstruction or an image cannot be used; the message names the file."""


class ImageReadError(SceneError):
    """An image file is missing or cannot be decoded; the message names the file."""


class ModelError(SfmDensifyError, ValueError):
    """A model file that cannot be used: not ONNX, wrong inputs, wrong output kind, bad checksum."""


class ModelNotFoundError(ModelError, FileNotFoundError):
    """No model file at the path, or none of that name in the cache folder."""


class DensifyError(SfmDensifyError, RuntimeError):
    """A run cannot proceed; the message says which file, folder or option is wrong."""


class EmptyResultError(DensifyError):
    """A run finished without a usable result (no view densified, or nothing fused)."""


class StageOutputError(DensifyError):
    """A stage (prior, alignment, refiner) returned an unusable result for one view; the
    depth stage skips that view with this message as the reason."""
