"""Synthetic world in the nuScenes on-disk format (``stp3 synth``). API documented in full below."""

from .writer import (
    AnnotationTruth,
    SampleTruth,
    SceneTruth,
    WorldSummary,
    build_world,
    generate_world,
    visibility_level,
)

__all__ = ["AnnotationTruth", "SampleTruth", "SceneTruth", "WorldSummary", "build_world", "generate_world",
           "visibility_level"]
