"""Typed configuration: dataclass schema + OmegaConf presets, files and dotted overrides.

Usage::

    cfg = load_config("tiny", ["model.encoder.name=efficientnet_b0", "lift.d_bound=[2,50,1]"])
    save_config(cfg, "run/config.yaml")
    assert load_config("run/config.yaml") == cfg

Presets live in ``stp3/configs/<name>.yaml`` and only override the schema defaults, which follow the paper's
appendix (nuScenes settings). Unknown keys and wrong types raise :class:`ConfigError` naming the key.

The package's parts: :mod:`~stp3.config.schema` (the dataclasses and the constants they use),
:mod:`~stp3.config.load` (presets, files, overrides, stored plain data -> Config), :mod:`~stp3.config.validate`
(ranges, choices, cross-key constraints), :mod:`~stp3.config.serialize` (Config -> plain data, YAML, hash). Import
the public names from here.
"""

from stp3.config.load import OPEN_MAPPINGS, config_from_dict, load_config, preset_names
from stp3.config.schema import (
    CAMERAS,
    DECODER_HEADS,
    LABEL_CONVENTIONS,
    PRECISIONS,
    BEVConfig,
    CellCostWeights,
    Config,
    CostWeights,
    DataConfig,
    DecoderConfig,
    DepthConfig,
    DistributionConfig,
    EgoConfig,
    EncoderConfig,
    HDMapLayerLoss,
    ImageConfig,
    InstanceConfig,
    LiftConfig,
    LoggingConfig,
    ModelConfig,
    OptimConfig,
    PlanningConfig,
    PredictionConfig,
    SemanticConfig,
    TemporalConfig,
    TimeConfig,
)
from stp3.config.serialize import config_hash, config_to_dict, config_to_yaml, save_config
from stp3.config.validate import MAX_BEV_CELLS, RANGES, validate
from stp3.errors import ConfigError

__all__ = [
    "BEVConfig",
    "CAMERAS",
    "CellCostWeights",
    "Config",
    "ConfigError",
    "CostWeights",
    "DECODER_HEADS",
    "DataConfig",
    "DecoderConfig",
    "DepthConfig",
    "DistributionConfig",
    "EgoConfig",
    "EncoderConfig",
    "HDMapLayerLoss",
    "ImageConfig",
    "InstanceConfig",
    "LABEL_CONVENTIONS",
    "LiftConfig",
    "LoggingConfig",
    "MAX_BEV_CELLS",
    "ModelConfig",
    "OPEN_MAPPINGS",
    "OptimConfig",
    "PRECISIONS",
    "PlanningConfig",
    "PredictionConfig",
    "RANGES",
    "SemanticConfig",
    "TemporalConfig",
    "TimeConfig",
    "config_from_dict",
    "config_hash",
    "config_to_dict",
    "config_to_yaml",
    "load_config",
    "preset_names",
    "save_config",
    "validate",
]
