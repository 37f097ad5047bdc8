"""The ``uniad`` planning protocol in UniAD's own BEV layout (columns along +x of the LiDAR frame, i.e. to the
right), against UniAD's formula worked out by hand and against UniAD's planning_metrics.py run in a subprocess.

UniAD (projects/mmdet3d_plugin/uniad/dense_heads/planning_head_plugin/planning_metrics.py): ``update`` negates x,
``evaluate_coll`` negates it again, so a LiDAR-frame point (x right, y forward) looks up row
``long((y - bx) / dx)`` and column ``long((x - bx) / dx)``; the box is the footprint polygon rasterized at the origin
(rows forward, columns right) shifted by ``(y / dx, x / dx)`` and truncated. In our frame (x forward, y left) that
is row from x and column from -y, on the occupancy with its columns reversed.
"""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from stp3.geometry import BEVGrid
from stp3.metrics import PlanningMetrics, PlanningProtocol

GRID = BEVGrid((-10.0, 10.0, 1.0), (-10.0, 10.0, 1.0), (-10.0, 10.0, 20.0))  # bx = -9.5, 20 x 20
T = 6
STP3_LAYOUT = PlanningProtocol("uniad_in_stp3_layout", False, ("vehicle",))  # the former `uniad`


def _rates(protocol, traj, occ_cells, step=0):
    """Point / box collision (%) at ``step`` of one straight plan at constant (x, y) per step, with the GT far
    away on the right (no GT collision), occupancy = the given (i, j) cells at every step."""
    occ = torch.zeros(1, T, 20, 20, dtype=torch.long)
    for i, j in occ_cells:
        occ[0, :, i, j] = 1
    gt = torch.zeros(1, T, 3)
    gt[0, :, 1] = -8.0
    m = PlanningMetrics(GRID, T, 0.5, protocol)
    m.update(traj.expand(1, T, 3), gt, None, occ)
    s = m.per_step()
    return s["point"][step], s["box"][step]


def test_point_on_the_lane_centre_between_two_lateral_cells():
    """(x, y) = (4, 0): y = 0 is the edge between our columns 9 ([-1, 0)) and 10 ([0, 1)). UniAD: right = -y = 0,
    column long((0 + 9.5) / 1) = 9 of its layout = our column 19 - 9 = 10, row long((4 + 9.5) / 1) = 13.
    ST-P3's layout reads column long((0 + 9.5) / 1) = 9 of ours."""
    traj = torch.tensor([[[4.0, 0.0, 0.0]]])
    assert _rates("uniad", traj, [(13, 10)])[0] == 100.0
    assert _rates("uniad", traj, [(13, 9)])[0] == 0.0
    assert _rates(STP3_LAYOUT, traj, [(13, 9)])[0] == 100.0
    assert _rates(STP3_LAYOUT, traj, [(13, 10)])[0] == 0.0


def test_box_shift_between_two_lateral_cells():
    """(x, y) = (4, 0.3). UniAD's box at the origin covers rows 8..12 and columns 9..10 of its layout (the
    polygon's column extent (-0.925 + 9.5) .. (0.925 + 9.5) = 8.575 .. 10.425); shifted by (4, -0.3) cells and
    truncated: rows 12..16, columns int(8.7), int(9.7) = 8, 9 = ours 11, 10. In ST-P3's layout the shift is +0.3:
    columns 9, 10. Cell (14, 11) is hit only in UniAD's layout, (14, 9) only in ST-P3's."""
    traj = torch.tensor([[[4.0, 0.3, 0.0]]])
    assert _rates("uniad", traj, [(14, 11)])[1] == 100.0
    assert _rates("uniad", traj, [(14, 9)])[1] == 0.0
    assert _rates(STP3_LAYOUT, traj, [(14, 9)])[1] == 100.0
    assert _rates(STP3_LAYOUT, traj, [(14, 11)])[1] == 0.0
    # both layouts cover column 10 (the real car at y = 0.3 spans y in [-0.625, 1.225]: columns 9, 10, 11)
    assert _rates("uniad", traj, [(14, 10)])[1] == _rates(STP3_LAYOUT, traj, [(14, 10)])[1] == 100.0


def random_cases(n: int, seed: int):
    """n samples on the paper grid (200 x 200 at 0.5 m): plans and GTs in [-5, 35] x [-10, 10] m on a 1/64 m
    lattice (exact in float32, so both codes see the same numbers; many points on cell edges), and occupancy of
    small random blobs, some around the plan's points."""
    g = torch.Generator().manual_seed(seed)
    gt = torch.zeros(n, T, 3)
    gt[..., 0] = torch.cumsum(torch.rand(n, T, generator=g) * 5, 1)
    gt[..., 1] = torch.cumsum(torch.randn(n, T, generator=g) * 0.8, 1)
    pred = gt.clone()
    pred[..., :2] += torch.randn(n, T, 2, generator=g) * 3.0
    edge = torch.rand(n, T, generator=g) < 0.3  # a third of the lateral positions exactly on a cell edge
    pred[..., 1] = torch.where(edge, torch.round(pred[..., 1] * 2) / 2, pred[..., 1])
    pred[..., :2] = torch.round(pred[..., :2] * 64) / 64
    gt[..., :2] = torch.round(gt[..., :2] * 64) / 64
    occ = torch.rand(n, T, 200, 200, generator=g) < 0.002
    i = ((pred[..., 0] + 49.75) / 0.5).long().clamp(0, 199)
    j_stp3 = ((pred[..., 1] + 49.75) / 0.5).long().clamp(0, 199)  # the point lookups of the two layouts
    j_uniad = 199 - ((-pred[..., 1] + 49.75) / 0.5).long().clamp(0, 199)
    for j in (j_stp3, j_uniad):
        for di, dj in ((0, 0), (0, 1), (0, -1), (3, 2), (-3, -2)):
            hit = torch.rand(n, T, generator=g) < 0.15
            b, t = torch.nonzero(hit, as_tuple=True)
            occ[b, t, (i[b, t] + di).clamp(0, 199), (j[b, t] + dj).clamp(0, 199)] = True
    return pred, gt, occ


UNIAD_RUNNER = textwrap.dedent("""
    import importlib.util, json, sys, types
    from pathlib import Path
    import torch

    repo, cases, out = Path(sys.argv[1]), sys.argv[2], sys.argv[3]
    plugin = repo / "projects/mmdet3d_plugin/uniad/dense_heads"

    class Metric(torch.nn.Module):  # stands in for pytorch_lightning.metrics.metric.Metric (its state API only)
        def __init__(self, compute_on_step=False):
            super().__init__()
        def add_state(self, name, default, dist_reduce_fx=None):
            setattr(self, name, default.clone())

    for name in ("pytorch_lightning", "pytorch_lightning.metrics", "pytorch_lightning.metrics.metric"):
        sys.modules[name] = types.ModuleType(name)
    sys.modules["pytorch_lightning.metrics.metric"].Metric = Metric

    def load(name, path):
        spec = importlib.util.spec_from_file_location(name, path)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
        return mod

    for pkg in ("uniadref", "uniadref.heads", "uniadref.heads.planning_head_plugin"):
        mod = types.ModuleType(pkg)
        mod.__path__ = []
        sys.modules[pkg] = mod
    load("uniadref.heads.occ_head_plugin", plugin / "occ_head_plugin/utils.py")
    pm = load("uniadref.heads.planning_head_plugin.planning_metrics",
              plugin / "planning_head_plugin/planning_metrics.py")
    d = torch.load(cases)
    metric = pm.PlanningMetric(n_future=d["pred"].shape[1])
    mask = torch.ones_like(d["pred"][..., :2])
    for b in range(d["pred"].shape[0]):  # one sample per call, as its test loop (batch 1)
        metric.update(d["pred"][b:b + 1].clone(), d["gt"][b:b + 1].clone(), mask[b:b + 1], d["seg"][b:b + 1])
    json.dump({"obj_col": metric.obj_col.tolist(), "obj_box_col": metric.obj_box_col.tolist(),
               "L2": metric.L2.tolist(), "total": int(metric.total)}, open(out, "w"))
""")


def test_uniad_protocol_equals_uniads_code_on_random_cases(tmp_path):
    repo = os.environ.get("UNIAD_REFERENCE_REPO")
    target = (
        Path(repo or "")
        / "projects/mmdet3d_plugin/uniad/dense_heads/planning_head_plugin/planning_metrics.py"
    )
    if not repo or not target.is_file():
        pytest.skip(
            "UniAD reference checkout not available: set UNIAD_REFERENCE_REPO to an OpenDriveLab/UniAD "
            "work tree (and skimage on PYTHONPATH via STP3_REFERENCE_DEPS, default /work/scratch/refdeps)"
        )
    grid = BEVGrid((-50.0, 50.0, 0.5), (-50.0, 50.0, 0.5), (-10.0, 10.0, 20.0))  # UniAD hard-codes this grid
    pred, gt, occ = random_cases(48, seed=3)
    # UniAD's inputs: LiDAR-frame (x right, y forward) = (-y, x) of ours; its segmentation columns run right
    to_lidar = lambda tr: torch.stack([-tr[..., 1], tr[..., 0]], -1)  # noqa: E731
    torch.save(
        {"pred": to_lidar(pred), "gt": to_lidar(gt), "seg": occ.flip(-1).long()}, tmp_path / "cases.pt"
    )
    env = dict(os.environ, PYTHONPATH=os.environ.get("STP3_REFERENCE_DEPS", "/work/scratch/refdeps"))
    proc = subprocess.run(
        [sys.executable, "-c", UNIAD_RUNNER, repo, str(tmp_path / "cases.pt"), str(tmp_path / "out.json")],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    ref = json.loads((tmp_path / "out.json").read_text())
    m = PlanningMetrics(grid, T, 0.5, "uniad")
    m.update(pred, gt, None, occ)
    assert ref["total"] == 48
    assert sum(ref["obj_box_col"]) >= 10 and sum(ref["obj_col"]) >= 5  # the cases do collide
    assert m.counter("point").tolist() == ref["obj_col"]
    assert m.counter("box").tolist() == ref["obj_box_col"]
    assert m.counter("l2").tolist() == pytest.approx(ref["L2"], rel=1e-5)
    # the former protocol (UniAD's formula in ST-P3's layout) differs on the same cases
    old = PlanningMetrics(grid, T, 0.5, STP3_LAYOUT)
    old.update(pred, gt, None, occ)
    assert (
        old.counter("box").tolist() != ref["obj_box_col"] or old.counter("point").tolist() != ref["obj_col"]
    )
