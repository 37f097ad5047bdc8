"""Configs out: plain data (checkpoints, JSON), YAML (run folders) and a short stable hash."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any, List, Optional

from omegaconf import OmegaConf

from stp3.config.schema import Config
from stp3.files import atomic_write


def config_to_dict(cfg: Config) -> dict[str, Any]:
    """Plain data (dicts, lists, numbers, strings): safe inside checkpoints and JSON."""
    return dataclasses.asdict(cfg)


def config_to_yaml(cfg: Config) -> str:
    return OmegaConf.to_yaml(OmegaConf.structured(cfg))


def save_config(cfg: Config, path: str | Path) -> None:
    """Write the resolved config as YAML (atomically)."""
    path = Path(path)
    with atomic_write(path) as tmp:
        tmp.write_text(config_to_yaml(cfg))


def config_hash(cfg: Config | dict, sections: Optional[List[str]] = None) -> str:
    """Short stable hash of the config (or of some of its top-level sections)."""
    data = config_to_dict(cfg) if isinstance(cfg, Config) else cfg
    if sections is not None:
        data = {k: data[k] for k in sections}
    return hashlib.sha1(json.dumps(data, sort_keys=True).encode()).hexdigest()[:12]
