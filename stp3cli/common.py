"""Options shared by several subcommands."""

from __future__ import annotations

import click

from stp3.config import load_config


def config_options(f):
    """--config NAME|FILE and repeated --set key=value."""
    f = click.option(
        "--set",
        "overrides",
        multiple=True,
        metavar="KEY=VALUE",
        help="Override a config value (repeatable), e.g. --set optim.lr=1e-4",
    )(f)
    f = click.option(
        "--config",
        "config_name",
        default="paper",
        show_default=True,
        help="Preset name (paper, tiny) or a YAML file; a preset wins over a file of the same name "
        "unless the argument has a suffix or a slash (./tiny).",
    )(f)
    return f


def resolve_config(config_name: str, overrides) -> "object":
    return load_config(config_name, list(overrides))
