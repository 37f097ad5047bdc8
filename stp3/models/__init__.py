"""The ST-P3 network (stp3.models.stp3.STP3) and its parts; the planner lives in stp3.models.planning. The stages
the network runs in, and their future frames, are the stage registry's (stp3.stages: NETWORK_STAGES,
future_frames_of_stage)."""

from stp3.models.stp3 import STP3

__all__ = ["STP3"]
