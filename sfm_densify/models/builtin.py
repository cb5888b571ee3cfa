"""Model files shipped inside the package (no download): their names, paths and hashes.

``ldcm-small`` is the project's own LDCM-small refiner (``python -m sfm_densify.train``;
provenance in the file's ``sfm_densify.provenance`` metadata). Its sha256 is checked before
the file is opened, so a damaged installation fails with a clear error instead of
refining with other weights.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import ModelNotFoundError

WEIGHTS_DIR = Path(__file__).with_name("weights")

#: built-in refiner name -> (file in ``weights/``, sha256)
BUILTIN_REFINER_FILES = {
    "ldcm-small": ("ldcm_small.onnx", "434b3d3621a64982e048c5fb59617e3056c107f5ecfebeb489d1d1d8d4d93365"),
}


def builtin_refiner_file(name: str) -> tuple[Path, str]:
    """Path and expected sha256 of a built-in refiner's ONNX file.

    Raises
    ------
    ModelNotFoundError
        When the file is not in the installed package.
    """
    file_name, sha256 = BUILTIN_REFINER_FILES[name]
    path = WEIGHTS_DIR / file_name
    if not path.is_file():
        raise ModelNotFoundError(f"built-in refiner {name!r}: {path} is missing from the installed package "
                                 "(reinstall sfm-densify, or pass --refiner none)")
    return path, sha256
