"""The ST-P3 network: perception (EAA), prediction (dual pathway), BEV decoding and, in stage ``planning``,
the planner (stp3.models.planning).

``STP3(cfg, stage)``, stage in {"perception", "prediction", "planning"}:

- perception: no future frames (F_m = 0), no planner;
- prediction: F_m = ``cfg.time.n_future`` future frames;
- planning: F_m = ``cfg.future_frames(True)`` = max(n_future, planning.horizon), and the planner.

Parameter names are the same in every stage, so a checkpoint of one stage initialises the next (the planner's
parameters are extra, under ``planner.``). In stage perception the present distribution and the predictor exist
but are unused; their parameters are frozen (requires_grad False) so that optimizers and DDP skip them.

``forward(batch) -> dict``; batch keys as in stp3/data/dataset.py (image: uint8, normalised by the network; intrinsics, extrinsics,
future_egomotion; in stage planning also command, speed, curvature, and, when present, gt_trajectory,
gt_trajectory_mask, which are only scored for the loss). With S' = R + F_m, outputs:

===================  ==========================  ===========================================================
key                  shape                       meaning
===================  ==========================  ===========================================================
segmentation         (B, S', 2, X, Y)            vehicle logits
pedestrian           (B, S', 2, X, Y)            pedestrian logits
hdmap                (B, 2L, X, Y)               present-frame map logits, channels 2l, 2l+1 = layer l of
                                                 ``data.hdmap_layers``
instance_center      (B, S', 1, X, Y)            centerness in [0, 1] (sigmoid)
instance_offset      (B, S', 2, X, Y)            offset to the instance centre (cells)
instance_flow        (B, S', 2, X, Y)            flow to the next frame (cells)
costvolume           (B, S', X, Y)               learned cost
depth                (B, R, N, D, H_e, W_e)      depth logits (bins of ``lift.d_bound``)
present_mu,          (B, latent)                 gaussian present distribution (F_m > 0)
present_log_sigma
present_log_prob     (B, latent, X, Y)           bernoulli present distribution (F_m > 0)
planner outputs      see stp3.models.planning    stage planning only: 'trajectories' (B, K, T, 3), 'costs'
                                                 (B, K), 'selected_trajectory', 'refined_trajectory'
                                                 (B, T, 3) and the planner's training terms, unchanged
===================  ==========================  ===========================================================
"""

from __future__ import annotations

import logging

import torch
from torch import nn

from stp3.config import Config
from stp3.data.images import normalize_images
from stp3.errors import UserError
from stp3.models.decoder import Decoder
from stp3.models.distributions import build_distribution
from stp3.models.encoder import Encoder
from stp3.models.lift import lift_splat, make_frustum
from stp3.models.prediction import PredictionTail, build_predictor
from stp3.models.recompute import recomputed
from stp3.models.temporal import TemporalModel, accumulate, past_egomotion_channels
from stp3.stages import future_frames_of_stage

log = logging.getLogger(__name__)


class STP3(nn.Module):
    """The whole network; see the module docstring for the stages and the output keys."""

    def __init__(self, cfg: Config, stage: str = "prediction"):
        super().__init__()
        self.cfg = cfg
        self.stage = stage
        self.n_future = future_frames_of_stage(cfg, stage)
        self.receptive_field = cfg.time.receptive_field
        self.recompute = cfg.model.recompute  # stp3/models/recompute.py
        self.bev_size = cfg.bev_size
        self.encoder = Encoder(cfg)
        self.temporal = TemporalModel(cfg)
        self.distribution = build_distribution(cfg)
        self.predictor = build_predictor(cfg)
        # the reference's spatial-GRU refinement of all frames (model.prediction.spatial_gru_blocks > 0)
        self.prediction_tail = PredictionTail(cfg) if cfg.model.prediction.spatial_gru_blocks > 0 else None
        self.decoder = Decoder(cfg)
        # the frustum depends on the config only: a buffer, but not in checkpoints
        self.register_buffer("frustum", make_frustum(cfg), persistent=False)
        if self.n_future == 0:
            for p in self.prediction_parameters():
                p.requires_grad_(False)
        self.planner = None
        if stage == "planning":
            from stp3.models.planning import Planner

            needed = ["segmentation", "hdmap", "costvolume"] + (
                ["pedestrian"] if cfg.semantic.use_pedestrian else []
            )
            lacking = [h for h in needed if h not in cfg.model.decoder.heads]
            if lacking:
                raise UserError(
                    f"config key 'model.decoder.heads': the planning stage needs the heads {lacking}"
                )
            self.planner = Planner(cfg)
            layers = cfg.data.hdmap_layers
            for name in ("drivable_area", "lane_divider"):
                if name not in layers:
                    log.warning(
                        "hdmap layer '%s' is not in data.hdmap_layers: the planner gets zeros for it", name
                    )
            self.front_camera = cfg.image.cameras.index(cfg.planning.front_camera)
        for (
            m
        ) in self.modules():  # after every module is built, the planner's included (as the reference does)
            if isinstance(m, nn.modules.batchnorm._BatchNorm):
                m.momentum = cfg.model.bn_momentum

    def prediction_parameters(self) -> list[nn.Parameter]:
        """Parameters used only when future frames are predicted (frozen in stage perception)."""
        mods = [self.distribution, self.predictor] + ([self.prediction_tail] if self.prediction_tail else [])
        return [p for m in mods for p in m.parameters()]

    # ------------------------------------------------------------------------------------------------ parts

    def _check_batch(self, batch: dict) -> None:
        for key in ("image", "intrinsics", "extrinsics", "future_egomotion"):
            if key not in batch:
                raise UserError(f"batch has no '{key}' (see stp3/data/dataset.py for the batch keys)")
        img = batch["image"]
        R, N = self.receptive_field, self.cfg.n_cameras
        H, W = self.cfg.image.final_dim
        if img.ndim != 6 or tuple(img.shape[1:]) != (R, N, 3, H, W):
            raise UserError(
                f"batch 'image' has shape {tuple(img.shape)}, expected (B, {R}, {N}, 3, {H}, {W}) "
                "for this config"
            )
        if batch["future_egomotion"].shape[1] < R - 1:
            raise UserError(
                f"batch 'future_egomotion' has {batch['future_egomotion'].shape[1]} frames, "
                f"need at least {R - 1}"
            )

    def perceive(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Encoder + lift + EAA + temporal model.

        -> (states (B, R, C_bev, X, Y), image features (B, R, N, C, H_e, W_e), depth logits (B, R, N, D, H_e, W_e)).
        """
        # uint8 images are normalised here, on the model's device (4x fewer bytes through the loader)
        img = normalize_images(batch["image"], self.cfg.image.mean, self.cfg.image.std)
        B, R, N = img.shape[:3]
        if self.cfg.model.encoder.past_grad or R == 1 or not torch.is_grad_enabled():
            feat, depth_logits = recomputed(self.encoder, img.flatten(0, 2), enabled=self.recompute)
            feat = feat.view(B, R, N, *feat.shape[1:])
            depth_logits = depth_logits.view(B, R, N, *depth_logits.shape[1:])
        else:  # past frames without gradient (model.encoder.past_grad=false), the present with it
            with torch.no_grad():
                f_past, d_past = self.encoder(img[:, : R - 1].flatten(0, 2))
            f_now, d_now = recomputed(self.encoder, img[:, R - 1].flatten(0, 1), enabled=self.recompute)
            feat = torch.cat(
                [f_past.view(B, R - 1, N, *f_past.shape[1:]), f_now.view(B, 1, N, *f_now.shape[1:])], 1
            )
            depth_logits = torch.cat(
                [d_past.view(B, R - 1, N, *d_past.shape[1:]), d_now.view(B, 1, N, *d_now.shape[1:])], 1
            )
        # geometry (no parameters) + pooling in one call: the points' cells are computed inside, never kept
        geo = torch.float64 if self.cfg.lift.geometry_dtype == "float64" else torch.float32
        bev = lift_splat(
            feat,
            depth_logits.softmax(3),
            self.frustum,
            batch["intrinsics"].to(geo),
            batch["extrinsics"].to(geo),
            batch["future_egomotion"].to(geo),
            self.cfg,
        )
        tcfg = self.cfg.model.temporal
        x = accumulate(bev, tcfg.accumulation_alpha, tcfg.accumulation)
        ego6 = past_egomotion_channels(batch["future_egomotion"].to(geo), R, tcfg.egomotion_euler).float()
        return recomputed(self.temporal, x, ego6, enabled=self.recompute), feat, depth_logits

    def forward(self, batch: dict) -> dict[str, torch.Tensor]:
        """batch (stp3/data/dataset.py keys) -> outputs (module docstring)."""
        self._check_batch(batch)
        R = self.receptive_field
        states, feat, depth_logits = self.perceive(batch)
        out: dict[str, torch.Tensor] = {}
        if self.n_future > 0:
            latent, params = self.distribution(states[:, -1])
            out.update(params)
            future = recomputed(
                self.predictor,
                states,
                latent,
                enabled=self.recompute,
                fn=lambda s, z: self.predictor(s, z, self.n_future),
            )
            if self.prediction_tail is not None:
                states = recomputed(self.prediction_tail, states, future, enabled=self.recompute)
            else:
                states = torch.cat([states, future], 1)
        out.update(
            recomputed(self.decoder, states, enabled=self.recompute, fn=lambda s: self.decoder(s, R - 1))
        )
        out["depth"] = depth_logits
        if self.planner is not None:
            out.update(self.plan(out, feat, batch))
        return out

    def planner_inputs(self, out: dict, feat: torch.Tensor, batch: dict) -> dict[str, torch.Tensor]:
        """The planner's inputs from the decoded outputs (shapes in stp3.models.planning.Planner).

        occupancy (B, T, X, Y) = 1 - (1 - p_vehicle)(1 - p_pedestrian) at frames R..R+T-1 (pedestrians only when
        ``semantic.use_pedestrian``); drivable, lane_divider (B, X, Y) present-frame probabilities (zeros when the
        layer is not in ``data.hdmap_layers``), detached when ``planning.detach_perception``; cost_volume (B, T, X, Y);
        front_feature (B, C, H_e, W_e).
        """
        R, T = self.receptive_field, self.cfg.planning.horizon
        p = out["segmentation"][:, R : R + T].softmax(2)[:, :, 1]
        if self.cfg.semantic.use_pedestrian:
            p_ped = out["pedestrian"][:, R : R + T].softmax(2)[:, :, 1]
            p = 1 - (1 - p) * (1 - p_ped)
        layers = self.cfg.data.hdmap_layers
        hd = out["hdmap"]
        B, _, X, Y = hd.shape

        def layer(name):
            if name not in layers:
                return hd.new_zeros(B, X, Y)
            i = layers.index(name)
            return hd[:, 2 * i : 2 * i + 2].softmax(1)[:, 1]

        drivable, lane = layer("drivable_area"), layer("lane_divider")
        if self.cfg.planning.detach_perception:  # see PlanningConfig.detach_perception
            p, drivable, lane = p.detach(), drivable.detach(), lane.detach()
        return {
            "occupancy": p,
            "drivable": drivable,
            "lane_divider": lane,
            "cost_volume": out["costvolume"][:, R : R + T],
            "front_feature": feat[:, R - 1, self.front_camera],
        }

    def plan(self, out: dict, feat: torch.Tensor, batch: dict) -> dict[str, torch.Tensor]:
        """Run the planner; returns its output dict unchanged."""
        for key in ("speed", "curvature", "command"):
            if key not in batch:
                raise UserError(f"batch has no '{key}', needed by the planning stage")
        inp = self.planner_inputs(out, feat, batch)
        # planning section's choices of what the costs read (GT maps in training, binary occupancy, detached
        # front features): kept in stp3.models.planning.inputs
        from stp3.models.planning.inputs import adjust_planner_inputs

        inp = adjust_planner_inputs(inp, out, batch, self.cfg, self.training)
        # the expert is only scored (for the margin loss, also in validation); selection and refinement never see it
        gt = batch.get("gt_trajectory")
        gt_mask = batch.get("gt_trajectory_mask")
        return self.planner(
            inp["occupancy"],
            inp["drivable"],
            inp["lane_divider"],
            inp["cost_volume"],
            batch["speed"],
            batch["curvature"],
            batch["command"].long(),
            inp["front_feature"],
            gt_trajectory=gt,
            gt_mask=gt_mask,
        )
