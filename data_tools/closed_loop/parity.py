"""Replay parity: the closed loop feeds a network what training fed it, for the same drive.

The expert drives routes in the loop (``run_route(..., replay=True)``: the ego follows the expert's script) while
the network observes and plans at every keyframe; the same routes are written as a nuScenes dataroot by the
synthetic writer (``write_world``), cached by ``stp3 preprocess`` (``run_preprocess``) and read back by
``SequenceDataset``. Per batch key the largest difference between the two paths at the same keyframes, and the
network's plans on both batches.

What is compared (the keys the network reads): image (mean absolute difference per camera image, grey levels),
intrinsics, extrinsics, the past egomotion (the loop cannot know the future: identity there, as after a scene's
end), speed, curvature, command, and the refined trajectory planned from each batch.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .agents import Agent, ModelAgent
from .engine import run_route
from .world_adapter import DriveWorld, Route, write_scenes

# key -> (tolerance, unit): what counts as equal inputs
TOLERANCES = {
    "image": (0.5, "grey levels (mean abs)"),
    "intrinsics": (1e-3, "px"),
    "extrinsics": (1e-3, ""),
    "future_egomotion": (1e-3, ""),
    "speed": (0.01, "m/s"),
    "curvature": (1e-3, "1/m"),
    "command": (0, "mismatches"),
    "plan": (0.05, "m"),
}


class _Recorder(Agent):
    """Plans with the network and keeps every batch it built and the plan (the plan is not executed: replay)."""

    uses_cameras = True

    def __init__(self, agent: ModelAgent):
        super().__init__(agent.cfg)
        self.agent = agent
        self.name = agent.name
        self.receptive_field = agent.receptive_field
        self.image_path = agent.image_path
        self.records: dict = {}

    def plan(self, obs) -> np.ndarray:
        batch = self.agent.batch(obs)
        plan = self.agent._run(batch)
        self.records[round(obs.time / self.dt)] = (batch, plan)
        return plan


@dataclass
class ParityResult:
    """Per key the largest difference over every compared keyframe (``worst``), the tolerances, the number of
    keyframes compared, per route the keyframes compared, and every keyframe's differences (``records``)."""

    worst: dict = field(default_factory=dict)
    steps: int = 0
    per_route: dict = field(default_factory=dict)
    records: list = field(default_factory=list)  # per keyframe: route, sample index, the difference per key

    @property
    def ok(self) -> bool:
        return self.steps > 0 and all(self.worst[k] <= TOLERANCES[k][0] for k in TOLERANCES)

    def table(self) -> str:
        lines = [f"{'key':<18} {'largest difference':>20} {'tolerance':>10}  unit", "-" * 64]
        for k, (tol, unit) in TOLERANCES.items():
            v = self.worst.get(k, float("nan"))
            flag = "" if v <= tol else "  EXCEEDS"
            lines.append(f"{k:<18} {v:>20.6g} {tol:>10g}  {unit}{flag}")
        lines.append(f"{self.steps} keyframes compared on {len(self.per_route)} routes")
        return "\n".join(lines)


def route_dataroot(world: DriveWorld, routes: list[Route], out_dir: Path, version: str = "v1.0-mini"):
    """Write the routes' scenes (their expert drive, actors, rig and grade) as a dataroot at ``out_dir``.
    Returns {scene name: route}."""
    from data_tools.synthetic.truth import SceneTruth, Tokens, scene_names

    names = scene_names(version, len(routes))
    tok = Tokens(world.seed)
    scenes = [
        SceneTruth(
            name=name,
            token=tok("scene", name),
            split=split,
            location=r.scene.location,
            scenario=r.scenario,
            world=r.scene,
            rig=r.rig,
        )
        for (name, split), r in zip(names, routes)
    ]
    write_scenes(world, scenes, out_dir, version)
    return {name: r for (name, _), r in zip(names, routes)}


def replay_parity(
    world: DriveWorld,
    routes: list[Route],
    agent: ModelAgent,
    work_dir: str | Path,
    version: str = "v1.0-mini",
) -> ParityResult:
    """Drive ``routes`` by replay with ``agent`` observing, write / preprocess / load them, compare (module
    docstring). ``work_dir`` receives the dataroot and the cache."""
    from data_tools.preprocess import PreprocessOptions, run_preprocess
    from stp3.data.dataset import SequenceDataset, collate

    work = Path(work_dir)
    cfg = copy.deepcopy(agent.cfg)
    cached = agent.image_path.get("images") == "cache"
    if cached:
        cfg.image.jpeg_quality = int(agent.image_path["jpeg_quality"])
    recorded = {}
    for r in routes:
        rec = _Recorder(agent)
        run_route(world, r, rec, replay=True)
        recorded[r.name] = rec.records
    by_name = route_dataroot(world, routes, work / "dataroot", version)
    run_preprocess(
        cfg,
        PreprocessOptions(
            dataroot=str(work / "dataroot"),
            version=version,
            out=str(work / "cache"),
            cache_images=cached,
            progress=False,
        ),
    )
    R = cfg.time.receptive_field
    res = ParityResult(worst={k: 0.0 for k in TOLERANCES})
    for split in ("train", "val"):
        ds = SequenceDataset(
            work / "cache",
            cfg,
            split,
            planning=True,
            dataroot=work / "dataroot",
            images="cache" if cached else "dataroot",
        )
        for idx, (si, p) in enumerate(ds.windows):
            route = by_name[ds.scenes[si].attrs["scene_name"]]
            hit = recorded[route.name].get(p)
            if (
                hit is None
            ):  # the loop plans from the takeover on; the dataset starts with its first full window
                continue
            loop_batch, loop_plan = hit
            data_batch = collate([ds[idx]])
            diff = _compare(loop_batch, data_batch, R)
            data_plan = agent._run({k: v for k, v in data_batch.items() if isinstance(v, torch.Tensor)})
            diff["plan"] = float(np.max(np.linalg.norm(data_plan[:, :2] - loop_plan[:, :2], axis=-1)))
            for k, v in diff.items():
                res.worst[k] = res.worst[k] + v if k == "command" else max(res.worst[k], v)
            res.records.append({"route": route.name, "scenario": route.scenario, "sample": int(p), **diff})
            res.steps += 1
            res.per_route[route.name] = res.per_route.get(route.name, 0) + 1
    return res


def _compare(loop: dict, data: dict, R: int) -> dict:
    """The differences per key of one keyframe's two batches (B = 1; image (1, R, N, 3, H, W) uint8, intrinsics /
    extrinsics (1, R, N, 3/4, 3/4), future_egomotion (1, S, 4, 4), speed / curvature / command (1,)): largest
    absolute difference (images: the largest per-image mean; egomotion: the R - 1 past transitions), command: 1
    where they differ."""
    out = {}
    a, b = loop["image"].double(), data["image"].double()
    out["image"] = float((a - b).abs().mean(dim=(-3, -2, -1)).max())
    for key in ("intrinsics", "extrinsics", "speed", "curvature"):
        out[key] = float((loop[key].double() - data[key].double()).abs().max())
    ego_l, ego_d = loop["future_egomotion"][:, : R - 1], data["future_egomotion"][:, : R - 1]
    out["future_egomotion"] = float((ego_l.double() - ego_d.double()).abs().max())
    out["command"] = int((loop["command"] != data["command"]).sum())
    return out
