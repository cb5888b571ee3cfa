"""The layout the project promises: one config, a core that never imports the demo, the CLI
installed under its own name."""

import ast
import dataclasses
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

import sfm_densify
from sfm_densify.config import PRESETS, DensifyConfig, cli_flag, option_fields
from sfm_densify.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
CORE = ROOT / "sfm_densify"


def _commands():
    from sfm_densify_cli.main import cli

    return {name: cli.commands[name] for name in ("run", "depth", "fuse", "example")}


def test_every_cli_option_is_one_config_field_with_the_same_default():
    fields_by_name = {f.name: (part, f) for part, f in option_fields()}
    defaults = PRESETS["default"].flat()
    # how to run, not what to compute: --scheduler names a Dask cluster (the API's client=)
    cli_only = {"overwrite", "strict", "no_progress", "verbose", "preset", "image_dir", "scene", "example_seed",
                "help", "scheduler"}
    for cmd_name, cmd in _commands().items():
        seen = set()
        for p in cmd.params:
            if isinstance(p, type(cmd.params[0])) and p.param_type_name == "argument":
                continue
            if p.name in cli_only:
                continue
            base = p.name.split("__alias")[0]
            assert base in fields_by_name, f"{cmd_name}: option {p.opts} is no config field"
            if "__alias" in p.name:
                assert p.hidden, f"{p.opts} is an alias and must be hidden"
                continue
            assert p.name not in seen, f"{cmd_name}: {p.name} spelled twice"
            seen.add(p.name)
            assert p.default == defaults[p.name], f"{cmd_name} {p.opts}: default {p.default} != {defaults[p.name]}"
            f = fields_by_name[p.name][1]
            assert (f.metadata.get("flag") or cli_flag(f.name)).split("/")[0] in p.opts
            assert f.metadata["help"].split(".")[0] in p.help
    # run exposes every user-facing field exactly once
    run_names = {p.name for p in _commands()["run"].params}
    assert set(fields_by_name) <= run_names


def test_presets_and_option_errors_name_the_option():
    assert DensifyConfig.from_preset("fast") == dataclasses.replace(PRESETS["fast"])
    cfg = DensifyConfig.from_preset("default", lam=2, voxel_size=0.5, mesh=False, device="cpu")
    assert (cfg.depth.lam, cfg.fusion.voxel_size, cfg.fusion.mesh, cfg.device) == (2.0, 0.5, False, "cpu")
    for bad, match in [({"voxel_size": 0}, r"voxel_size \(--voxel-size\) must be > 0"),
                       ({"consistency_views": -1}, r"consistency_views .* must be >= 0"),
                       ({"max_views": -1}, r"max_views .* must be >= 1"),
                       ({"weight_threshold": float("nan")}, r"weight_threshold .* finite"),
                       ({"consistency_tol": -1}, r"consistency_tol .* must be > 0"),
                       ({"min_support": -3}, r"min_support .* must be >= 0"),
                       ({"min_support": 5}, r"min_support .* <= that"),
                       ({"holdout_fraction": 1.0}, r"holdout_fraction .* < 1"),
                       ({"alignment": "magic"}, r"alignment .* one of poisson, global, lwlr"),
                       ({"max_image_size": 3}, r"max_image_size .* >= 16.*\(or -1\)"),
                       ({"lam": "x"}, r"lam .* must be a number"),
                       ({"prior_sha256": "abc"}, r"prior_sha256 .* 64 hex digits"),
                       ({"mv_sweep_planes": 2}, r"mv_sweep_planes \(--mv-sweep-planes\) must be 0 \(off\) or at least 3"),
                       ({"voxelsize": 1}, r"unknown option.*did you mean 'voxel_size'")]:
        with pytest.raises(ConfigError, match=match):
            DensifyConfig.from_preset("default", **bad)
    with pytest.raises(ConfigError, match="unknown preset 'slow'"):
        DensifyConfig.from_preset("slow")


def _imports(path: Path) -> set[str]:
    """Absolute names of the modules a file imports (relative imports resolved)."""
    rel = path.relative_to(ROOT).with_suffix("")
    package = list(rel.parts[:-1])
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.add(mod)
            out |= {f"{mod}.{a.name}" for a in node.names}
    return out


def test_no_core_module_imports_the_demo():
    # demo (the example and its evaluation) and train (LDCM-small's training) sit outside the core
    core = [p for p in CORE.rglob("*.py") if not {"demo", "train"} & set(p.relative_to(CORE).parts)]
    assert len(core) > 15
    for p in core:
        bad = {m for m in _imports(p) if m.startswith("sfm_densify.demo") or m.startswith("sfm_densify_cli")}
        assert not bad, f"{p.relative_to(ROOT)} imports {sorted(bad)}"
    # and importing the package does not load it
    code = "import sys, sfm_densify; print(any(m.startswith('sfm_densify.demo') for m in sys.modules))"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "False", r.stderr[-2000:]


def test_public_names_stay_importable():
    from sfm_densify.align import (disparity_to_depth, global_align, global_align_disparity,  # noqa: F401
                                   lwlr_align, poisson_align)
    from sfm_densify.fusion import TSDFFusion  # noqa: F401
    from sfm_densify.pipeline import densify_view  # noqa: F401
    from sfm_densify.priors import PlanarPrior  # noqa: F401
    from sfm_densify.scene import iter_views, load_view_image, read_reconstruction  # noqa: F401
    from sfm_densify.sparse import sparse_depth_for_view  # noqa: F401

    for name in sfm_densify.__all__:
        assert hasattr(sfm_densify, name)
    for exc in ("ConfigError", "SceneError", "ImageReadError", "ModelError", "ModelNotFoundError",
                "DensifyError", "EmptyResultError"):
        assert issubclass(getattr(sfm_densify, exc), sfm_densify.SfmDensifyError)


def test_wheel_installs_no_cli_package(tmp_path):
    """A built wheel holds sfm_densify and sfm_densify_cli, and no top-level ``cli``; in this
    environment ``import cli`` fails outside the checkout."""
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q",
                        "-w", str(tmp_path), str(ROOT)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    (wheel,) = tmp_path.glob("sfm_densify-*.whl")
    tops = {n.split("/")[0] for n in zipfile.ZipFile(wheel).namelist()}
    assert "sfm_densify" in tops and "sfm_densify_cli" in tops
    assert "cli" not in tops
    # the built-in LDCM-small refiner is package data, with its recorded sha256
    names = zipfile.ZipFile(wheel).namelist()
    assert "sfm_densify/models/weights/ldcm_small.onnx" in names
    assert "sfm_densify/train/network.py" in names
    print(f"wheel {wheel.name}: {wheel.stat().st_size / 2**20:.1f} MiB")
    entry = [n for n in zipfile.ZipFile(wheel).namelist() if n.endswith("entry_points.txt")]
    assert "sfm_densify_cli.main:main" in zipfile.ZipFile(wheel).read(entry[0]).decode()
    r = subprocess.run([sys.executable, "-c", "import cli"], capture_output=True, text=True, cwd=tmp_path,
                       timeout=60)
    assert r.returncode != 0 and "No module named 'cli'" in r.stderr
