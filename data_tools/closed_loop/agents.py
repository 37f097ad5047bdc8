"""Who drives: the network, and the baselines that make its numbers mean something, behind one interface.

Every agent returns a plan: (T, 3) = (x, y, yaw) of the future rear-axle poses at dt, 2 dt, ... in the present
ego frame (docs/design.md's trajectory convention), from an :class:`Observation`; an agent that knows its speed
and curvature at the waypoints may return (T, 5) = (x, y, yaw, speed, curvature) (the expert does), otherwise the
controller takes them from the poses (control.py).

- ``model``: the ST-P3 network of a planning checkpoint (its refined trajectory);
- ``ego-mlp``: :class:`stp3.models.baselines.EgoMLP` from an ego-mlp checkpoint (speed, curvature, command only);
- ``constant-velocity``: straight ahead at the current speed (stp3.metrics.planning.constant_velocity_trajectory);
- ``constant-motion``: the current speed and yaw rate kept, an arc (stp3.metrics.planning.constant_motion_trajectory,
  the open-loop constant-motion baseline's own function);
- ``expert``: the world's own route follower: the scripted ego drive the route was generated with, from wherever
  the ego is (recovery.py: on its script it is the script; off it, it returns to its lane and never gets ahead
  of the script's own position).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from stp3.errors import UserError

AGENTS = ("model", "constant-velocity", "constant-motion", "ego-mlp", "expert")
log = logging.getLogger(__name__)


@dataclass
class Observation:
    """What an agent may use at a keyframe: time (s), ego pose (4, 4) ego -> world, speed (m/s), curvature
    (1/m), command (LEFT 0 / FORWARD 1 / RIGHT 2), frames (the last R sensors.CameraFrame, oldest first; empty
    for agents without cameras) and, for the expert only, the route and the ego's exact state (6,) = (x, y,
    yaw, v, k, a)."""

    time: float
    pose: np.ndarray
    speed: float
    curvature: float
    command: int
    frames: list = field(default_factory=list)
    route: object = None
    state: Optional[tuple] = None


def load_model(checkpoint: str | Path, device: str = "cpu"):
    """(model in eval mode, its config, checkpoint dict): the one place of the closed loop that loads
    checkpoints (repoint here when checkpoint loading moves)."""
    from stp3.checkpoint import load_trained_model

    return load_trained_model(checkpoint, device)


class Agent:
    name = "agent"
    uses_cameras = False
    receptive_field = 1
    image_path: dict = {"images": "dataroot"}  # how camera frames are made (sensors.camera_frame)

    def __init__(self, cfg):
        self.cfg = cfg
        self.horizon = int(cfg.planning.horizon)
        self.dt = float(cfg.time.dt)

    def plan(self, obs: Observation) -> np.ndarray:
        raise NotImplementedError


class ConstantVelocityAgent(Agent):
    name = "constant-velocity"

    def plan(self, obs: Observation) -> np.ndarray:
        from stp3.metrics.planning import constant_velocity_trajectory

        v = torch.tensor([max(obs.speed, 0.0)], dtype=torch.float64)
        return constant_velocity_trajectory(v, self.horizon, self.dt)[0].numpy()


def arc_motion(speed: float, curvature: float, dt: float) -> np.ndarray:
    """The rigid motion (4, 4) of dt seconds along the arc of constant ``speed`` (m/s) and ``curvature`` (1/m)
    from the origin: the pose of the ego dt later in its present frame (heading change speed x curvature x dt)."""
    d = speed * dt  # arc length
    dyaw = curvature * d
    if abs(dyaw) < 1e-12:  # straight: the limit of the arc's formulas
        x, y = d, 0.0
    else:
        x, y = math.sin(dyaw) / curvature, (1.0 - math.cos(dyaw)) / curvature
    M = np.eye(4)
    M[:2, :2] = [[math.cos(dyaw), -math.sin(dyaw)], [math.sin(dyaw), math.cos(dyaw)]]
    M[0, 3], M[1, 3] = x, y
    return M


class ConstantMotionAgent(Agent):
    """The present speed AND yaw rate kept over the horizon: an arc of the present curvature at the present speed.

    The closed-loop counterpart of the open-loop constant-motion baseline, by the same definition and the same
    function: ``stp3.metrics.planning.constant_motion_trajectory`` repeats one keyframe interval's rigid motion M
    (pose k = M^k, constant speed and yaw rate). Open loop, M is the last past interval's egomotion; here it is
    the motion of one interval along the arc of the ego status the network reads (the CAN-bus speed and
    curvature, as constant velocity's speed), :func:`arc_motion`. Returns (T, 5): the poses with that constant
    speed and curvature (the controller then follows the arc exactly within its limits). A negative speed is
    taken as 0 (standing), as constant velocity does."""

    name = "constant-motion"

    def plan(self, obs: Observation) -> np.ndarray:
        """The arc of ``obs``' speed and curvature at dt, 2 dt, ..., T dt: (T, 5) = (x, y, yaw, speed, curvature)."""
        from stp3.metrics.planning import constant_motion_trajectory

        v, k = max(float(obs.speed), 0.0), float(obs.curvature)
        # the function takes the egomotion mapping the earlier frame into the later one: the motion's inverse
        E = torch.from_numpy(np.linalg.inv(arc_motion(v, k, self.dt)))[None]
        poses = constant_motion_trajectory(E, self.horizon)[0].double().numpy()  # (T, 3)
        return np.column_stack([poses, np.full(self.horizon, v), np.full(self.horizon, k)])


class ExpertAgent(Agent):
    """The recovering expert (recovery.py) on the route's script (the world's ego drive), in the present ego
    frame, with its speed and curvature at each waypoint: (T, 5). On the script it is the script's own poses at
    t + k dt; from anywhere else it returns to the script's lane, at or behind the script's position."""

    name = "expert"

    def __init__(self, cfg):
        super().__init__(cfg)
        self._script = (None, None)  # (route, its recovery.Script): built once per route

    def script(self, route):
        if self._script[0] is not route:
            self._script = (route, route.script())
        return self._script[1]

    def plan(self, obs: Observation) -> np.ndarray:
        from .recovery import recovery_plan

        if obs.state is not None:
            state = obs.state[:4]
        else:  # the pose and the measured speed
            state = (obs.pose[0, 3], obs.pose[1, 3], math.atan2(obs.pose[1, 0], obs.pose[0, 0]), obs.speed)
        return recovery_plan(self.script(obs.route), obs.time, state, obs.pose, self.horizon, self.dt)


class _TorchAgent(Agent):
    def __init__(self, model, cfg, device: str):
        super().__init__(cfg)
        self.model = model
        self.device = torch.device(device)

    @torch.no_grad()
    def _run(self, batch: dict) -> np.ndarray:
        batch = {k: v.to(self.device) for k, v in batch.items()}
        out = self.model(batch)
        return out["refined_trajectory"][0].detach().double().cpu().numpy()


class EgoMLPAgent(_TorchAgent):
    name = "ego-mlp"

    def plan(self, obs: Observation) -> np.ndarray:
        return self._run(
            {
                "speed": torch.tensor([obs.speed], dtype=torch.float32),
                "curvature": torch.tensor([obs.curvature], dtype=torch.float32),
                "command": torch.tensor([obs.command], dtype=torch.int64),
            }
        )


class ModelAgent(_TorchAgent):
    name = "model"
    uses_cameras = True

    def __init__(self, model, cfg, device: str, image_path: dict | None = None):
        super().__init__(model, cfg, device)
        self.receptive_field = int(cfg.time.receptive_field)
        if image_path is not None:
            self.image_path = dict(image_path)

    def batch(self, obs: Observation) -> dict:
        """The network's batch (B = 1, sensors.build_batch) of an observation."""
        from .sensors import build_batch

        return build_batch(obs.frames, obs.speed, obs.curvature, obs.command, self.cfg)

    def plan(self, obs: Observation) -> np.ndarray:
        return self._run(self.batch(obs))


# config sections that decide what a network computes: a checkpoint must have been trained with the same
_MODEL_SECTIONS = ("bev", "image", "lift", "time", "model", "planning", "data")


def _config_difference(a, b) -> Optional[str]:
    """First dotted key whose value differs between two configs (in the model-defining sections), or None."""
    from stp3.config import config_to_dict

    da, db = config_to_dict(a), config_to_dict(b)

    def walk(x, y, prefix):
        if isinstance(x, dict) and isinstance(y, dict):
            for k in sorted(set(x) | set(y)):
                r = walk(x.get(k), y.get(k), f"{prefix}.{k}" if prefix else k)
                if r:
                    return r
            return None
        return None if x == y else f"{prefix} (checkpoint: {x}, given: {y})"

    for sec in _MODEL_SECTIONS:
        if sec == "data":  # loader settings do not change the network; the map layers do
            r = walk(da[sec].get("hdmap_layers"), db[sec].get("hdmap_layers"), "data.hdmap_layers")
        else:
            r = walk(da.get(sec), db.get(sec), sec)
        if r:
            return r
    return None


def training_image_path(ckpt: dict, source) -> dict:
    """The image path of the data a checkpoint was trained on (its ``data_source``: cached JPEGs re-encoded at
    the cache's quality, or the dataroot's files). A checkpoint written before it was recorded: the config's
    ``data.cache_images``, with a warning (the dataset reads cached images whenever the cache holds them, so the
    flag may be wrong)."""
    src = ckpt.get("data_source")
    if isinstance(src, dict) and src.get("images") == "cache":
        q = src.get("jpeg_quality")
        if isinstance(q, int):
            return {"images": "cache", "jpeg_quality": q}
        raise UserError(
            f"checkpoint {source} was trained on caches of several JPEG qualities ({q}); "
            "the closed loop cannot feed it one image path"
        )
    if isinstance(src, dict) and src.get("images") == "dataroot":
        return {"images": "dataroot"}
    cfg = ckpt.get("config", {})
    data, image = cfg.get("data", {}), cfg.get("image", {})
    log.warning(
        "checkpoint %s does not record how its training images were made; assuming %s (config "
        "data.cache_images)",
        source,
        "cached JPEGs" if data.get("cache_images") else "the dataroot's files",
    )
    if data.get("cache_images"):
        return {"images": "cache", "jpeg_quality": int(image.get("jpeg_quality", 95))}
    return {"images": "dataroot"}


def make_agent(kind: str, checkpoint: Optional[str | Path] = None, cfg=None, device: str = "cpu") -> Agent:
    """The agent ``kind`` (AGENTS). ``model`` and ``ego-mlp`` need a checkpoint of that stage; the checkpoint's
    own config is used, and a given ``cfg`` must agree with it on every model-defining key (else one UserError
    naming the key). The other agents use ``cfg`` (horizon, dt)."""
    if kind not in AGENTS:
        raise UserError(f"unknown agent {kind!r}: use one of {', '.join(AGENTS)}")
    if kind in ("model", "ego-mlp"):
        if checkpoint is None:
            raise UserError(
                f"--agent {kind} needs --checkpoint (a checkpoint of the "
                f"{'planning' if kind == 'model' else 'ego-mlp'} stage)"
            )
        model, ckpt_cfg, ckpt = load_model(checkpoint, device)
        stage = ckpt.get("stage", "planning")
        if kind == "model" and stage != "planning":
            hint = "use --agent ego-mlp" if stage == "ego-mlp" else "train the planning stage first"
            raise UserError(
                f"checkpoint {checkpoint} is of stage '{stage}', --agent model needs a planning "
                f"checkpoint ({hint})"
            )
        if kind == "ego-mlp" and stage != "ego-mlp":
            raise UserError(
                f"checkpoint {checkpoint} is of stage '{stage}', --agent ego-mlp needs an ego-mlp "
                "checkpoint (stp3 train --stage ego-mlp)"
            )
        if cfg is not None:
            diff = _config_difference(ckpt_cfg, cfg)
            if diff:
                raise UserError(
                    f"checkpoint {checkpoint} was trained with another config: {diff}; drop "
                    "--config/--set to use the checkpoint's own config"
                )
        if kind == "ego-mlp":
            return EgoMLPAgent(model, ckpt_cfg, device)
        return ModelAgent(model, ckpt_cfg, device, training_image_path(ckpt, checkpoint))
    if cfg is None:
        from stp3.config import load_config

        cfg = load_config("tiny")
    if kind == "constant-motion":
        return ConstantMotionAgent(cfg)
    return ConstantVelocityAgent(cfg) if kind == "constant-velocity" else ExpertAgent(cfg)
