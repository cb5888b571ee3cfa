"""``python -m sfm_densify_cli``: the same as the ``sfm-densify`` command."""

from .main import main

main()
