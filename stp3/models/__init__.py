"""The ST-P3 network (stp3.models.stp3.STP3) and its parts; the planner lives in stp3.models.planning."""

from stp3.models.stp3 import STAGES, STP3, future_frames_of_stage

__all__ = ["STP3", "STAGES", "future_frames_of_stage"]
