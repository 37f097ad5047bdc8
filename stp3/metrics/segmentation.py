"""Intersection-over-union of binary BEV masks, accumulated over a split (FIERY / ST-P3 style).

IoU = TP / (TP + FP + FN) with TP, FP, FN summed over every pixel of every evaluated sample (a dataset-level
ratio, not a mean of per-sample IoUs), in percent.
"""

from __future__ import annotations

from typing import Dict, Optional, Sequence

import torch

from stp3.errors import UserError
from stp3.metrics import CounterMetric, safe_ratio


def logits_to_mask(logits: torch.Tensor, dim: int) -> torch.Tensor:
    """Two-class logits -> boolean foreground mask by argmax (class 1 wins ties only if strictly larger).

    logits: (..., 2, ...) with the class axis at ``dim``; returns the same shape without that axis."""
    if logits.shape[dim] != 2:
        raise UserError(f"expected 2 class logits on axis {dim}, got shape {tuple(logits.shape)}")
    return logits.argmax(dim=dim) == 1


class BinaryIoU(CounterMetric):
    """Dataset-level IoU (%) of a binary mask. Counters: tp, fp, fn (pixels)."""

    def __init__(self) -> None:
        super().__init__()
        for name in ("tp", "fp", "fn"):
            self.add_counter(name)

    def update(self, pred: torch.Tensor, target: torch.Tensor, valid: Optional[torch.Tensor] = None) -> None:
        """pred, target: (...) any shape, bool or {0, 1}; valid: same shape, bool, pixels to count (default all)."""
        if pred.shape != target.shape:
            raise UserError(
                f"IoU: prediction shape {tuple(pred.shape)} != target shape {tuple(target.shape)}"
            )
        p = pred.bool()
        t = target.bool()
        if valid is not None:
            v = valid.bool()
            p = p & v
            t = t & v
        self.counter("tp").add_(float((p & t).sum()))
        self.counter("fp").add_(float((p & ~t).sum()))
        self.counter("fn").add_(float((~p & t).sum()))

    def iou(self) -> float:
        tp, fp, fn = (self.counter(k) for k in ("tp", "fp", "fn"))
        return float(safe_ratio(tp, tp + fp + fn, 100.0))

    def compute(self) -> Dict[str, float]:
        return {"iou": self.iou()}


# The four columns of the paper's Table 1, in its order after "mean".
PERCEPTION_CLASSES = ("drivable_area", "lane_divider", "vehicle", "pedestrian")


class PerceptionMetrics(CounterMetric):
    """Present-frame IoU (%) of drivable area, lane divider (the paper's "lane"), vehicle, pedestrian and their mean.

    Map layers are read from ``hdmap`` by their position in ``hdmap_layers`` (cfg.data.hdmap_layers); a class whose
    layer is not configured is left out of the result and of the mean.
    """

    def __init__(
        self,
        hdmap_layers: Sequence[str],
        output_present: int,
        target_present: Optional[int] = None,
        use_pedestrian: bool = True,
    ) -> None:
        super().__init__()
        self.hdmap_layers = list(hdmap_layers)
        self.output_present = output_present
        self.target_present = output_present if target_present is None else target_present
        self.use_pedestrian = use_pedestrian
        for name in self.classes:
            self.add_child(name, BinaryIoU())

    @classmethod
    def from_config(cls, cfg, output_present: Optional[int] = None, target_present: Optional[int] = None):
        r = cfg.time.receptive_field - 1
        return cls(
            cfg.data.hdmap_layers,
            r if output_present is None else output_present,
            r if target_present is None else target_present,
            cfg.semantic.use_pedestrian,
        )

    @property
    def classes(self) -> list:
        out = []
        for name in PERCEPTION_CLASSES:
            if name in ("drivable_area", "lane_divider") and name not in self.hdmap_layers:
                continue
            if name == "pedestrian" and not self.use_pedestrian:
                continue
            out.append(name)
        return out

    def update(self, outputs: Dict[str, torch.Tensor], batch: Dict[str, torch.Tensor]) -> None:
        """outputs: 'segmentation', 'pedestrian' (B, S', 2, X, Y) logits, 'hdmap' (B, 2L, X, Y) logits;
        batch: 'segmentation', 'pedestrian' (B, S, X, Y), 'hdmap' (B, L, X, Y) (stp3/data/dataset.py)."""
        ro, rt = self.output_present, self.target_present
        for name in self.classes:
            if name in ("vehicle", "pedestrian"):
                key = "segmentation" if name == "vehicle" else "pedestrian"
                pred = logits_to_mask(outputs[key][:, ro], dim=1)
                target = batch[key][:, rt]
            else:
                layer = self.hdmap_layers.index(name)
                pred = logits_to_mask(outputs["hdmap"][:, 2 * layer : 2 * layer + 2], dim=1)
                target = batch["hdmap"][:, layer]
            self.child(name).update(pred, target)

    def compute(self) -> Dict[str, float]:
        res = {name: self.child(name).iou() for name in self.classes}
        vals = torch.tensor([v for v in res.values()], dtype=torch.float64)
        defined = vals[~torch.isnan(vals)]
        res["mean"] = float(defined.mean()) if len(defined) else float("nan")
        return res

    def undefined_reasons(self) -> Dict[str, str]:
        out = {
            name: f"no {name} cell in the labels or the predictions of the present frames: IoU = 0 / 0 (ST-P3 "
            f"reports {'1' if name in ('drivable_area', 'lane_divider') else '0'} there)"
            for name in self.classes
        }
        out["mean"] = "no class IoU is defined"
        return out


class SequenceIoU(CounterMetric):
    """ST-P3 ``evaluate.py``'s vehicle and pedestrian IoU (%): TP / FP / FN summed over the present frame and EVERY
    future frame the outputs hold (output frames ``output_present`` .. S'-1 against the batch frames from
    ``target_present``), over all samples. So its frames follow the checkpoint's stage: present only for a
    perception checkpoint, present + ``time.n_future`` for prediction, present + max(F, horizon) for planning, as
    evaluate.py with each released config (N_FUTURE_FRAMES 0 / 4 / 6). Argmax masks, no threshold."""

    def __init__(
        self, output_present: int, target_present: Optional[int] = None, use_pedestrian: bool = True
    ):
        super().__init__()
        self.output_present = output_present
        self.target_present = output_present if target_present is None else target_present
        self.use_pedestrian = use_pedestrian
        self.add_counter("frames")  # scored frames per sample (1 + future), the same for every batch
        for name in self.classes:
            self.add_child(name, BinaryIoU())

    @classmethod
    def from_config(cls, cfg, output_present: Optional[int] = None, target_present: Optional[int] = None):
        r = cfg.time.receptive_field - 1
        return cls(
            r if output_present is None else output_present,
            r if target_present is None else target_present,
            cfg.semantic.use_pedestrian,
        )

    @property
    def classes(self) -> list:
        return ["vehicle", "pedestrian"] if self.use_pedestrian else ["vehicle"]

    def update(self, outputs: Dict[str, torch.Tensor], batch: Dict[str, torch.Tensor]) -> None:
        """outputs: 'segmentation', 'pedestrian' (B, S', 2, X, Y) logits; batch: 'segmentation', 'pedestrian'
        (B, S, X, Y) with S - target_present >= S' - output_present."""
        ro, rt = self.output_present, self.target_present
        n = outputs["segmentation"].shape[1] - ro
        if batch["segmentation"].shape[1] - rt < n:
            raise UserError(
                f"evaluate.py IoU: outputs have {n} frames from the present, the batch has "
                f"{batch['segmentation'].shape[1] - rt}"
            )
        self.counter("frames").fill_(n)
        for name in self.classes:
            key = "segmentation" if name == "vehicle" else "pedestrian"
            self.child(name).update(logits_to_mask(outputs[key][:, ro:], dim=2), batch[key][:, rt : rt + n])

    def compute(self) -> Dict[str, float]:
        res = {f"{name}_iou": self.child(name).iou() for name in self.classes}
        res["frames"] = float(self.counter("frames"))
        return res

    def undefined_reasons(self) -> Dict[str, str]:
        return {
            f"{name}_iou": f"no {name} cell in the labels or the predictions of the scored frames: IoU = 0 / 0 "
            "(ST-P3 reports 0 there)"
            for name in self.classes
        }
