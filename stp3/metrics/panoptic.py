"""Future instance segmentation quality: FIERY's temporally consistent video panoptic quality (vehicles).

Per frame, a predicted instance p and a ground-truth instance g match when IoU(p, g) > 0.5 (so each is matched at
most once). Over a sequence (one sample's evaluated frames), FIERY's temporal rule keeps, per ground-truth id, the
predicted id it was last matched to; a match (g, p) with g previously matched to a different id p' is an id switch
and counts as one false positive AND one false negative instead of a true positive. Unmatched ground-truth
instances of a frame are false negatives, unmatched predicted instances false positives. Summed over all frames
and samples:

    PQ = sum_TP IoU / (TP + FP/2 + FN/2),   SQ = sum_TP IoU / TP,   RQ = TP / (TP + FP/2 + FN/2)   (in %)

(FIERY's code clamps the denominators at 1; here an empty denominator gives NaN.)
"""

from __future__ import annotations

from typing import Dict, Optional

import torch

from stp3.errors import UserError
from stp3.metrics import CounterMetric, safe_ratio
from stp3.metrics.segmentation import BinaryIoU, logits_to_mask
from stp3.postprocess import predict_instances, static_instances, unique_ids


def match_instances(pred: torch.Tensor, gt: torch.Tensor, iou_threshold: float = 0.5):
    """Match the instances of one frame by IoU.

    pred, gt: (X, Y) int64 ids, 0 = background. Returns (gt_ids (M,), pred_ids (M,), ious (M,) float64) of the
    matched pairs, and the ids present in each frame: (gt_present (G,), pred_present (P,))."""
    g_ids, g_inv = unique_ids(gt.reshape(-1).long())
    p_ids, p_inv = unique_ids(pred.reshape(-1).long())
    G, P = len(g_ids), len(p_ids)
    joint = torch.bincount(g_inv * P + p_inv, minlength=G * P).reshape(G, P).double()
    union = joint.sum(1, keepdim=True) + joint.sum(0, keepdim=True) - joint
    iou = joint / union.clamp_min(1)
    # background is not an instance
    iou[g_ids == 0, :] = 0
    iou[:, p_ids == 0] = 0
    gi, pi = torch.nonzero(iou > iou_threshold, as_tuple=True)
    return g_ids[gi], p_ids[pi], iou[gi, pi], g_ids[g_ids > 0], p_ids[p_ids > 0]


class PanopticQuality(CounterMetric):
    """Video PQ / SQ / RQ (%) of one thing class. Counters: iou (sum over TPs), tp, fp, fn."""

    def __init__(self, temporally_consistent: bool = True, iou_threshold: float = 0.5) -> None:
        super().__init__()
        self.temporally_consistent = temporally_consistent
        self.iou_threshold = iou_threshold
        for name in ("iou", "tp", "fp", "fn"):
            self.add_counter(name)

    def update(self, pred_instance: torch.Tensor, gt_instance: torch.Tensor) -> None:
        """pred_instance, gt_instance: (B, S, X, Y) int64 ids (0 = background); ids consistent over S within a
        sample. The temporal rule runs over the S frames of each sample, in order."""
        if pred_instance.shape != gt_instance.shape or pred_instance.dim() != 4:
            raise UserError(
                f"PQ: prediction {tuple(pred_instance.shape)} and target {tuple(gt_instance.shape)} "
                "must both be (B, S, X, Y)"
            )
        tp = fp = fn = 0
        iou_sum = 0.0
        B, S = gt_instance.shape[:2]
        for b in range(B):
            last_match: Dict[int, int] = {}  # gt id -> predicted id it was last matched to
            for s in range(S):
                g, p, ious, g_all, p_all = match_instances(
                    pred_instance[b, s], gt_instance[b, s], self.iou_threshold
                )
                for gid, pid, v in zip(g.tolist(), p.tolist(), ious.tolist()):
                    if self.temporally_consistent and gid in last_match and last_match[gid] != pid:
                        fp += 1  # id switch: neither a true positive nor silently forgiven
                        fn += 1
                    else:
                        tp += 1
                        iou_sum += v
                    last_match[gid] = pid
                fn += len(g_all) - len(g)
                fp += len(p_all) - len(p)
        self.counter("tp").add_(tp)
        self.counter("fp").add_(fp)
        self.counter("fn").add_(fn)
        self.counter("iou").add_(iou_sum)

    def compute(self) -> Dict[str, float]:
        tp, fp, fn, iou = (self.counter(k) for k in ("tp", "fp", "fn", "iou"))
        den = tp + fp / 2 + fn / 2
        return {
            "pq": float(safe_ratio(iou, den, 100.0)),
            "sq": float(safe_ratio(iou, tp, 100.0)),
            "rq": float(safe_ratio(tp, den, 100.0)),
        }


class PredictionMetrics(CounterMetric):
    """Future vehicle IoU and video PQ / SQ / RQ of the model, and of the Static baseline, on the same samples.

    Evaluated frames: the present and the following ``n_future`` frames (FIERY's and ST-P3's evaluation includes the
    present frame in the "future" metrics; ``include_present=False`` drops it). Output frame ``output_present``
    is aligned with batch frame ``target_present``. Static baseline: the present frame's predicted segmentation and
    instances copied into every evaluated frame.
    """

    def __init__(
        self,
        n_future: int,
        output_present: int,
        target_present: Optional[int] = None,
        include_present: bool = True,
        postprocess: Optional[dict] = None,
        use_pedestrian: bool = False,
    ) -> None:
        super().__init__()
        self.n_future = n_future
        self.output_present = output_present
        self.target_present = output_present if target_present is None else target_present
        self.include_present = include_present
        self.postprocess = dict(postprocess or {})
        self.use_pedestrian = use_pedestrian  # also the future pedestrian IoU, on the same frames
        self.add_child("iou", BinaryIoU())
        if use_pedestrian:
            self.add_child("pedestrian_iou", BinaryIoU())
        self.add_child("pq", PanopticQuality())
        self.add_child("static_iou", BinaryIoU())
        self.add_child("static_pq", PanopticQuality())

    @classmethod
    def from_config(
        cls,
        cfg,
        output_present: Optional[int] = None,
        target_present: Optional[int] = None,
        include_present: bool = True,
    ):
        r = cfg.time.receptive_field - 1
        return cls(
            cfg.time.n_future,
            r if output_present is None else output_present,
            r if target_present is None else target_present,
            include_present,
            use_pedestrian=cfg.semantic.use_pedestrian,
        )

    def update(
        self,
        outputs: Dict[str, torch.Tensor],
        batch: Dict[str, torch.Tensor],
        pred_instance: Optional[torch.Tensor] = None,
    ) -> None:
        """outputs: 'segmentation' (B, S', 2, X, Y), 'instance_center' (B, S', 1, X, Y), 'instance_offset',
        'instance_flow' (B, S', 2, X, Y); batch: 'segmentation', 'instance' (B, S, X, Y).
        pred_instance: optional precomputed (B, 1 + n_future, X, Y) consistent ids from the present on."""
        ro, rt, n = self.output_present, self.target_present, self.n_future
        if outputs["segmentation"].shape[1] < ro + 1 + n or batch["segmentation"].shape[1] < rt + 1 + n:
            raise UserError(
                f"prediction metrics need {n} future frames after the present: outputs have "
                f"{outputs['segmentation'].shape[1]} frames (present {ro}), batch has "
                f"{batch['segmentation'].shape[1]} (present {rt})"
            )
        first = 0 if self.include_present else 1
        seg_pred = logits_to_mask(outputs["segmentation"][:, ro : ro + 1 + n], dim=2)  # (B, 1+n, X, Y)
        seg_gt = batch["segmentation"][:, rt : rt + 1 + n].bool()
        gt_inst = batch["instance"][:, rt : rt + 1 + n].long()
        # a model without instance heads (e.g. the released ST-P3 planning checkpoint) is scored on IoU only:
        # its PQ/SQ/RQ stay undefined (null in metrics.json)
        self.has_instances = pred_instance is not None or "instance_center" in outputs
        if pred_instance is None and self.has_instances:
            pred_instance = predict_instances(outputs, start=ro, stop=ro + 1 + n, **self.postprocess)
        static_seg = seg_pred[:, :1].expand_as(seg_pred)

        self.child("iou").update(seg_pred[:, first:], seg_gt[:, first:])
        if self.use_pedestrian:
            ped_pred = logits_to_mask(outputs["pedestrian"][:, ro + first : ro + 1 + n], dim=2)
            self.child("pedestrian_iou").update(
                ped_pred, batch["pedestrian"][:, rt + first : rt + 1 + n].bool()
            )
        self.child("static_iou").update(static_seg[:, first:], seg_gt[:, first:])
        # ids were linked from the present on; the scored frames are [first:]
        if self.has_instances:
            static_inst = static_instances(pred_instance[:, 0], 1 + n)
            self.child("pq").update(pred_instance[:, first:], gt_inst[:, first:])
            self.child("static_pq").update(static_inst[:, first:], gt_inst[:, first:])

    def compute(self) -> Dict[str, float]:
        res = {
            "iou": self.child("iou").iou(),
            **self.child("pq").compute(),
            "static_iou": self.child("static_iou").iou(),
        }
        res.update({f"static_{k}": v for k, v in self.child("static_pq").compute().items()})
        if self.use_pedestrian:
            res["pedestrian_iou"] = self.child("pedestrian_iou").iou()
        return res

    def undefined_reasons(self) -> Dict[str, str]:
        out = {}
        for pre in ("", "static_"):
            out[f"{pre}iou"] = (
                "no vehicle cell in the labels or the predictions of the scored frames: IoU = 0 / 0"
            )
            out[f"{pre}pq"] = out[f"{pre}rq"] = (
                "no instance in the labels or the predictions of the scored frames (TP + FP/2 + FN/2 = 0)"
            )
            out[f"{pre}sq"] = "no matched instance in the scored frames (TP = 0)"
            if not getattr(self, "has_instances", True):
                out[f"{pre}pq"] = out[f"{pre}sq"] = out[f"{pre}rq"] = "the model has no instance heads"
        out["pedestrian_iou"] = "no pedestrian cell in the labels or the predictions of the scored frames"
        return out
