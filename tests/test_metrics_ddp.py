"""Counters all-reduced over 2 gloo processes give the numbers of one process that saw every sample."""

import os
import tempfile

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp


def _worker(rank, world, init_file, out_file):
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    from test_metrics_planning import GRID, T, _two_sample_world

    from stp3.metrics import BinaryIoU, PlanningMetrics

    pred, gt, veh, ped = _two_sample_world()
    m = PlanningMetrics(GRID, T, 0.5, "stp3")
    m.update(pred[rank : rank + 1], gt[rank : rank + 1], None, veh[rank : rank + 1], ped[rank : rank + 1])
    iou = BinaryIoU()
    iou.update(
        torch.tensor([1, 1]) if rank == 0 else torch.tensor([0, 1]),
        torch.tensor([1, 0]) if rank == 0 else torch.tensor([1, 1]),
    )
    m.all_reduce()
    iou.all_reduce()
    if rank == 0:
        torch.save({"planning": m.compute(), "iou": iou.compute()}, out_file)
    dist.destroy_process_group()


def test_all_reduce_over_two_gloo_ranks():
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "res.pt")
        os.environ["PYTHONPATH"] = os.pathsep.join(
            [os.path.dirname(__file__), os.environ.get("PYTHONPATH", "")]
        )
        mp.spawn(_worker, args=(2, os.path.join(tmp, "init"), out), nprocs=2, join=True)
        res = torch.load(out, weights_only=True)
    p = res["planning"]
    assert p["samples"] == 2
    assert p["l2_3s"] == pytest.approx(sum(1.5 * t for t in range(1, 7)) / 6)
    assert p["collision_box_2s"] == pytest.approx(50 / 4)
    assert p["collision_box_3s"] == pytest.approx(100 / 6)
    assert res["iou"]["iou"] == pytest.approx(50.0)  # tp 2, fp 1, fn 1 over both ranks
