"""Click options generated from :mod:`sfm_densify.config`: no option is spelled twice.

Each config field becomes one option (``voxel_size`` -> ``--voxel-size``) with the
field's help text, unit and the ``default`` preset's value as its shown default. Only
options given on the command line override the chosen ``--preset``; click's parameter
source tells which.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Iterable

import click
from click.core import ParameterSource

from sfm_densify.config import PRESETS, cli_flag, option_fields

#: The options that only the command line has (not part of a config).
PARTS_ALL = ("depth", "fusion", "top")


def _param_type(f: dataclasses.Field):
    kind = str(f.type)
    if f.metadata.get("choices"):
        return click.Choice(list(f.metadata["choices"]))
    if kind.startswith("bool"):
        return bool
    if "float" in kind:
        return click.FLOAT
    if "int" in kind and "Union" not in kind:
        return click.INT
    return click.STRING


def _help(f: dataclasses.Field) -> str:
    text = f.metadata["help"]
    unit = f.metadata.get("unit")
    return f"{text} Unit: {unit}." if unit else text


def preset_default(part: str, name: str):
    """The ``default`` preset's value of one option."""
    cfg = PRESETS["default"]
    section = cfg if part == "top" else getattr(cfg, part)
    return getattr(section, name)


def _make_options(f: dataclasses.Field, part: str) -> list:
    meta = f.metadata
    default = preset_default(part, f.name)
    if meta.get("flag"):
        return [click.option(meta["flag"], f.name, default=default, show_default=True, help=_help(f))]
    opts = [click.option(cli_flag(f.name), f.name, type=_param_type(f), default=default,
                         show_default=default is not None, metavar=meta.get("metavar"), help=_help(f))]
    for k, alias in enumerate(meta.get("hidden_aliases", ())):
        opts.append(click.option(alias, f"{f.name}__alias{k}", type=_param_type(f), default=None, hidden=True,
                                 help=f"Same as {cli_flag(f.name)} (kept for one release)."))
    return opts


def config_options(parts: Iterable[str] = PARTS_ALL) -> Callable:
    """Decorator adding ``--preset`` and one option per config field of ``parts``."""
    parts = tuple(parts)

    def deco(func):
        options = []
        for part, f in option_fields():
            if part in parts and f.metadata.get("cli", True):
                options += _make_options(f, part)
        options.append(click.option(
            "--preset", type=click.Choice(list(PRESETS)), default="default", show_default=True,
            help="Named set of option values; options given on the command line override it. 'fast': "
                 "embedded planar prior + Poisson alignment, no refiner, no multi-view stage; "
                 "'default': what a plain run uses."))
        for o in reversed(options):
            func = o(func)
        return func

    return deco


def pop_config_overrides(ctx: click.Context, kw: dict, parts: Iterable[str] = PARTS_ALL) -> tuple[str, dict]:
    """Remove the config options from ``kw``; return ``(preset, overrides)`` where the
    overrides are the options given on the command line (or through a hidden alias)."""
    preset = kw.pop("preset", "default")
    overrides = {}
    for part, f in option_fields():
        if part not in parts or f.name not in kw:
            continue
        value = kw.pop(f.name)
        if ctx.get_parameter_source(f.name) not in (ParameterSource.DEFAULT, ParameterSource.DEFAULT_MAP, None):
            overrides[f.name] = value
        for k in range(len(f.metadata.get("hidden_aliases", ()))):
            alias = kw.pop(f"{f.name}__alias{k}", None)
            if alias is not None and f.name not in overrides:
                overrides[f.name] = alias
    return preset, overrides
