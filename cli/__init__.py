"""The sfm-densify command line (click), installed as the ``sfm_densify_cli`` package."""
