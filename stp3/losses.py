"""ST-P3's training objective (paper Sec. 3.4): every term separately, plus the uncertainty-weighted total.

``STP3Loss(cfg, stage)`` is an nn.Module holding one learnable log-variance s_k per term (Kendall et al. 2018,
homoscedastic uncertainty): total = sum_k 0.5 exp(-s_k) L_k + 0.5 s_k, plus the auxiliary depth term with the
fixed weight ``depth.loss_weight`` (pseudo-depth supervision of the lift; a learned weight could switch it off).
``forward(outputs, batch) -> dict`` of scalars: the terms below (unweighted) and 'total'.

Terms (targets as in stp3/data/dataset.py; S' = R + F_m, the output frames; targets are cut to S'):

- segmentation, pedestrian: top-k cross-entropy: per-pixel cross-entropy with class weights
  (``semantic.vehicle_weights`` / ``pedestrian_weights``), the largest ``semantic.top_k_ratio`` of the pixels of
  every (sample, frame), averaged (the BEV is mostly background);
- hdmap_<layer> per layer of ``data.hdmap_layers``: top-k cross-entropy with the layer's class weights and top-k
  share from ``semantic.hdmap.<layer>`` (the reference's: lane_divider [1, 5] on its hardest 25 % of pixels,
  drivable_area [1, 1] on every pixel); a layer not listed there uses ``semantic.hdmap_weights`` and
  ``semantic.top_k_ratio``. As in the reference, the weighted per-pixel losses are averaged (not divided by the
  sum of the weights, as F.cross_entropy's 'mean' would);
- instance_center: L2; instance_offset, instance_flow: L1 over the elements whose target is not
  ``instance.ignore_index``;
- depth: cross-entropy of the depth logits against batch['depth'] bins, ignoring ``depth.ignore_index``
  (when ``depth.enabled``);
- planning_margin, planning_l1 (stage planning): stp3.models.planning.planning_loss.

Future frames are discounted: frame R-1+k (k >= 1 steps after the present) is weighted by
``semantic.future_discount``^k; past and present frames by 1.

No KL term: FIERY's KL(present || future) needs a future distribution conditioned on the future labels, which the
ST-P3 paper neither describes nor lists in its loss; we follow the paper. Consequence: the present Gaussian's
sigma is free, and in evaluation the mean is used anyway.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from stp3.config import Config
from stp3.errors import UserError
from stp3.stages import future_frames_of_stage


def frame_weights(n_frames: int, present_index: int, discount: float, dtype=torch.float32, device=None):
    """(S',) weights: 1 up to the present, discount^k at k frames after it."""
    k = (torch.arange(n_frames, dtype=dtype, device=device) - present_index).clamp(min=0)
    return torch.as_tensor(discount, dtype=dtype, device=device) ** k


def topk_cross_entropy(
    logits: torch.Tensor,
    target: torch.Tensor,
    class_weights: torch.Tensor | None,
    top_k_ratio: float,
    weights: torch.Tensor | None = None,
    ignore_index: int = -100,
) -> torch.Tensor:
    """Top-k cross-entropy, scalar.

    logits (B, S, K, X, Y); target (B, S, X, Y) int64 class ids; class_weights (K,) or None; weights (S,)
    per-frame factors applied before the selection, or None. Per (sample, frame), the k = max(1,
    int(top_k_ratio X Y)) largest weighted per-pixel losses are averaged; then the mean over samples and frames.
    """
    B, S, K, X, Y = logits.shape
    loss = F.cross_entropy(
        logits.reshape(B * S, K, X, Y).float(),
        target.reshape(B * S, X, Y),
        weight=class_weights,
        reduction="none",
        ignore_index=ignore_index,
    ).view(B, S, X * Y)
    if weights is not None:
        loss = loss * weights.view(1, S, 1)
    k = max(1, int(top_k_ratio * X * Y))
    if k >= X * Y:  # every pixel: no selection needed
        return loss.mean()
    return loss.topk(k, dim=-1, sorted=False).values.mean()


def masked_l1(
    pred: torch.Tensor, target: torch.Tensor, ignore_value: float, weights: torch.Tensor
) -> torch.Tensor:
    """pred, target (B, S, C, X, Y); weights (S,) -> sum(|pred - target| w_t over the elements whose target is
    not ``ignore_value``) / their count (0 when there are none)."""
    valid = target != ignore_value
    err = (pred.float() - torch.where(valid, target, torch.zeros_like(target))).abs()
    w = valid.float() * weights.view(1, -1, 1, 1, 1)
    return (err * w).sum() / valid.sum().clamp(min=1)


def weighted_l2(pred: torch.Tensor, target: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """pred, target (B, S, C, X, Y); weights (S,) -> mean of (pred - target)^2 w_t."""
    return ((pred.float() - target) ** 2 * weights.view(1, -1, 1, 1, 1)).mean()


def depth_cross_entropy(logits: torch.Tensor, target: torch.Tensor, ignore_index: int) -> torch.Tensor:
    """logits (B, R, N, D, H_e, W_e); target (B, R, N, H_e, W_e) bins -> mean CE over the pixels with a depth
    (0 when none has one)."""
    D = logits.shape[3]
    lg = logits.reshape(-1, D, *logits.shape[-2:]).float()
    tg = target.reshape(-1, *target.shape[-2:])
    loss = F.cross_entropy(lg, tg, ignore_index=ignore_index, reduction="sum")
    return loss / (tg != ignore_index).sum().clamp(min=1)


class STP3Loss(nn.Module):
    """The losses of a stage with learnable uncertainty weights; see the module docstring.

    forward(outputs (STP3's dict), batch (dataset dict)) -> {term: scalar, ..., 'total': scalar}.
    """

    def __init__(self, cfg: Config, stage: str):
        super().__init__()
        self.cfg = cfg
        self.stage = stage
        self.n_future = future_frames_of_stage(cfg, stage)
        self.present = cfg.time.receptive_field - 1
        sem = cfg.semantic
        self.register_buffer("vehicle_weights", torch.tensor(sem.vehicle_weights, dtype=torch.float32))
        self.register_buffer("pedestrian_weights", torch.tensor(sem.pedestrian_weights, dtype=torch.float32))
        self.register_buffer("hdmap_weights", torch.tensor(sem.hdmap_weights, dtype=torch.float32))
        # per map layer: class weights (2,) and top-k share; not persistent (they come from the config), so that
        # the loss state of checkpoints keeps its keys
        self.hdmap_top_k = {}
        for layer in cfg.data.hdmap_layers:
            h = sem.hdmap.get(layer)
            w, k = (h.weights, h.top_k_ratio) if h is not None else (sem.hdmap_weights, sem.top_k_ratio)
            self.register_buffer(
                f"hdmap_weights_{layer}", torch.tensor(w, dtype=torch.float32), persistent=False
            )
            self.hdmap_top_k[layer] = float(k)
        names = ["segmentation"] + (["pedestrian"] if sem.use_pedestrian else [])
        names += [f"hdmap_{layer}" for layer in cfg.data.hdmap_layers]
        names += ["instance_center", "instance_offset", "instance_flow"]
        if stage == "planning":
            names += ["planning_margin", "planning_l1"]
        self.weighted_terms = names
        # s_k = log sigma_k^2, 0 at start (every weight 0.5)
        self.log_variance = nn.ParameterDict({n: nn.Parameter(torch.zeros(())) for n in names})

    def uncertainty_weights(self) -> dict[str, float]:
        """Current factor 0.5 exp(-s_k) of every term, for logging."""
        return {n: float(0.5 * torch.exp(-s.detach())) for n, s in self.log_variance.items()}

    def _target(self, batch: dict, key: str, n_frames: int) -> torch.Tensor:
        if key not in batch:
            raise UserError(f"batch has no '{key}', needed by the {self.stage} loss")
        t = batch[key]
        if t.shape[1] < n_frames:
            raise UserError(
                f"batch '{key}' has {t.shape[1]} frames, the {self.stage} outputs have {n_frames}"
            )
        return t[:, :n_frames]

    def forward(self, outputs: dict, batch: dict) -> dict[str, torch.Tensor]:
        cfg, sem = self.cfg, self.cfg.semantic
        S = outputs["segmentation"].shape[1]
        fw = frame_weights(S, self.present, sem.future_discount, device=outputs["segmentation"].device)
        terms: dict[str, torch.Tensor] = {}
        terms["segmentation"] = topk_cross_entropy(
            outputs["segmentation"],
            self._target(batch, "segmentation", S),
            self.vehicle_weights,
            sem.top_k_ratio,
            fw,
        )
        if sem.use_pedestrian:
            terms["pedestrian"] = topk_cross_entropy(
                outputs["pedestrian"],
                self._target(batch, "pedestrian", S),
                self.pedestrian_weights,
                sem.top_k_ratio,
                fw,
            )
        if "hdmap" not in batch:
            raise UserError(f"batch has no 'hdmap', needed by the {self.stage} loss")
        for i, layer in enumerate(cfg.data.hdmap_layers):
            logits = outputs["hdmap"][:, 2 * i : 2 * i + 2].float()
            target = batch["hdmap"][:, i]
            terms[f"hdmap_{layer}"] = topk_cross_entropy(
                logits[:, None],
                target[:, None],
                getattr(self, f"hdmap_weights_{layer}"),
                self.hdmap_top_k[layer],
            )
        ign = float(cfg.instance.ignore_index)
        terms["instance_center"] = weighted_l2(
            outputs["instance_center"], self._target(batch, "centerness", S), fw
        )
        terms["instance_offset"] = masked_l1(
            outputs["instance_offset"], self._target(batch, "offset", S), ign, fw
        )
        terms["instance_flow"] = masked_l1(outputs["instance_flow"], self._target(batch, "flow", S), ign, fw)
        if self.stage == "planning":
            from stp3.models.planning import planning_loss

            if "gt_trajectory" not in batch:
                raise UserError("batch has no 'gt_trajectory', needed by the planning loss")
            terms.update(
                planning_loss(
                    outputs,
                    batch["gt_trajectory"],
                    batch.get("gt_trajectory_mask"),
                    cfg.planning.loss_weights,
                    cfg.planning.loss_formulation,
                )
            )
        total = sum(
            0.5 * torch.exp(-self.log_variance[n]) * terms[n] + 0.5 * self.log_variance[n]
            for n in self.weighted_terms
        )
        if cfg.depth.enabled and "depth" in batch:
            terms["depth"] = depth_cross_entropy(outputs["depth"], batch["depth"], cfg.depth.ignore_index)
            total = total + cfg.depth.loss_weight * terms["depth"]
        terms["total"] = total
        return terms
