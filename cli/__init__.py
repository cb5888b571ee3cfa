"""The sfm-densify command line (click)."""
