"""Configs in: schema defaults <- a preset or YAML file <- dotted ``key=value`` overrides, and stored plain data.

Every path into a :class:`~stp3.config.schema.Config` ends in :func:`stp3.config.validate.validate`; unknown keys,
wrong types, resolver calls and bad values raise :class:`~stp3.errors.ConfigError` naming the key or the file.
"""

from __future__ import annotations

import copy
import os
import re
from importlib import resources
from pathlib import Path
from typing import Any, List, Optional

import yaml
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from stp3.config.schema import Config
from stp3.config.validate import validate
from stp3.errors import ConfigError

OPEN_MAPPINGS = ("semantic.hdmap.",)  # mappings whose new entries an override may add (one per map layer)


def preset_names() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files("stp3.configs").iterdir() if p.name.endswith(".yaml"))


def _format_error(err: OmegaConfBaseException) -> str:
    key = getattr(err, "full_key", None)
    msg = str(err).splitlines()[0] if str(err) else type(err).__name__
    if key:
        return f"config key '{key}': {msg}"
    return f"config: {msg}"


# A resolver call ``${name:...}`` (``oc.env``, ``oc.decode``, ...), possibly nested. Resolvers reach outside the
# config (the environment above all): a shared YAML or a --set could copy secrets into config.yaml and checkpoints,
# so they are refused everywhere; plain references to other keys (``${bev.x_bound}``) stay allowed.
_RESOLVER = re.compile(r"\$\{\s*[A-Za-z_][\w.]*\s*:")


def _refuse_resolvers(data, where: str, prefix: str = "") -> None:
    """ConfigError naming the first key of ``data`` (plain dicts / lists / scalars) whose value calls a resolver."""
    if isinstance(data, dict):
        for k, v in data.items():
            _refuse_resolvers(v, where, f"{prefix}.{k}" if prefix else str(k))
    elif isinstance(data, (list, tuple)):
        for v in data:
            _refuse_resolvers(v, where, prefix)
    elif isinstance(data, str) and _RESOLVER.search(data):
        raise ConfigError(
            f"config key '{prefix or '?'}' in {where}: interpolation with a resolver (e.g. "
            "${oc.env:VAR}) is not allowed; write the value itself"
        )


def _looks_like_path(arg: str) -> bool:
    """A --config argument with a suffix or a folder separator is a file; anything else may name a preset."""
    return Path(arg).suffix != "" or "/" in arg or os.sep in arg


_YAML_KINDS = {yaml.SequenceNode: "a list", yaml.ScalarNode: "text"}


def _load_file(path: Path):
    """One YAML file -> DictConfig; ConfigError naming the file when it is not a YAML mapping of sections."""
    if path.is_dir():
        raise ConfigError(
            f"config {path} is a folder; pass a YAML file or a preset name ({', '.join(preset_names())})"
        )
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        text = path.read_text(encoding="utf-8")
        # compose (no construction, aliases not expanded) tells a mapping from a list or plain text cheaply
        root = yaml.compose(text, Loader=yaml.SafeLoader)
    except UnicodeDecodeError:
        raise ConfigError(f"config file {path} is not a text (YAML) file") from None
    except yaml.YAMLError as e:  # yaml errors carry positions; keep the first line
        raise ConfigError(f"config file {path} is not valid YAML: {str(e).splitlines()[0]}") from None
    if root is not None and not isinstance(root, yaml.MappingNode):
        kind = _YAML_KINDS.get(type(root), "not a mapping")
        if isinstance(root, yaml.ScalarNode) and re.fullmatch(
            r"[-+0-9.eE_]+|\.inf|\.nan", root.value.strip()
        ):
            kind = "a number"
        raise ConfigError(
            f"config file {path} is {kind}, not a YAML mapping of sections (bev:, image:, optim:, ...)"
        )
    try:
        src = OmegaConf.load(path)
    except Exception as e:
        raise ConfigError(f"config file {path} is not valid YAML: {str(e).splitlines()[0]}") from None
    _refuse_resolvers(OmegaConf.to_container(src, resolve=False), f"config file {path}")
    return src


def _read_source(name_or_file: str):
    names = preset_names()
    # presets win over a file or folder of the same name in the working directory (a run folder named `paper`)
    if name_or_file in names and not _looks_like_path(name_or_file):
        text = resources.files("stp3.configs").joinpath(f"{name_or_file}.yaml").read_text()
        return OmegaConf.create(text)
    path = Path(name_or_file)
    if _looks_like_path(name_or_file) or path.exists():
        return _load_file(path)
    raise ConfigError(
        f"unknown config preset '{name_or_file}' (presets: {', '.join(names)}; or pass a YAML file)"
    )


def load_config(name_or_file: str = "paper", overrides: Optional[List[str]] = None) -> Config:
    """Schema defaults <- preset or YAML file <- dotted ``key=value`` overrides, validated.

    Raises ConfigError naming the key for unknown keys, wrong types or inconsistent values.
    """
    schema = OmegaConf.structured(Config)
    try:
        merged = OmegaConf.merge(schema, _read_source(name_or_file))
        for item in overrides or []:
            if "=" not in item:
                raise ConfigError(f"override '{item}' is not of the form key=value")
            key, value = (x.strip() for x in item.split("=", 1))
            _refuse_resolvers(value, "--set", key)
            if OmegaConf.select(merged, key, default="__missing__") == "__missing__" and not key.startswith(
                OPEN_MAPPINGS
            ):
                raise ConfigError(f"config key '{key}': unknown key")
            merged = OmegaConf.merge(merged, OmegaConf.from_dotlist([item]))
        cfg = OmegaConf.to_object(merged)
    except OmegaConfBaseException as e:
        raise ConfigError(_format_error(e)) from None
    validate(cfg)
    return cfg


def _legacy_planning(data: dict[str, Any]) -> dict[str, Any]:
    """Configs saved before ``planning.cost_style`` existed (checkpoints, run folders) keep the planner they were
    trained with: the area cost, predicted costs in training, an unweighted smooth L1."""
    pc = data.get("planning")
    if isinstance(pc, dict) and "cost" in pc and "cost_style" not in pc:
        data = copy.deepcopy(data)
        data["planning"].update(cost_style="area", train_costs_from="predicted", loss_weights=[1.0, 1.0])
    return data


def config_from_dict(data: dict[str, Any]) -> Config:
    """Inverse of :func:`config_to_dict`, validated like a file."""
    _refuse_resolvers(data, "the stored config")
    data = _legacy_planning(data)
    try:
        cfg = OmegaConf.to_object(
            OmegaConf.merge(OmegaConf.structured(Config), OmegaConf.create(copy.deepcopy(data)))
        )
    except OmegaConfBaseException as e:
        raise ConfigError(_format_error(e)) from None
    validate(cfg)
    return cfg
