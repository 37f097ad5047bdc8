"""Our planner under paper-reference computes what the official ST-P3 planner computes.

The reference (a checkout of OpenDriveLab/ST-P3, STP3_REFERENCE_REPO) runs in a subprocess through
tests/reference/planner_driver.py on random valid inputs with random weights; here the same inputs, converted to
our frame (x forward, y left), go through our modules. Extra import paths for the reference's dependencies
(fvcore, scikit-image, ...): STP3_REFERENCE_DEPS (os.pathsep-separated).
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from stp3.compat.planning_map import OUR_PREFIX, planning_reference_constants, planning_reference_map
from stp3.config import load_config
from stp3.models.planning import Planner, planning_loss
from stp3.models.planning.sampler import ReferenceDraws, reference_trajectory_set

REPO = os.environ.get("STP3_REFERENCE_REPO", "")
pytestmark = pytest.mark.skipif(
    not REPO or not Path(REPO, "stp3", "models", "planning_model.py").is_file(),
    reason="needs a checkout of OpenDriveLab/ST-P3: set STP3_REFERENCE_REPO (and STP3_REFERENCE_DEPS for its "
    "dependencies) to compare the planner with the reference",
)

COST = {
    "SAFETY": 1.0,
    "LAMBDA": 1.0,
    "HEADWAY": 1.0,
    "LRDIVIDER": 10.0,
    "COMFORT": 0.1,
    "PROGRESS": 0.5,
    "VOLUME": 100.0,
}
BASE = {
    "batch": 3,
    "x_bound": [-16.0, 16.0, 0.5],
    "y_bound": [-16.0, 16.0, 0.5],
    "n_future": 6,
    "sample_num": 300,
    "channels": 64,
    "feature_hw": [8, 16],
    "gru_state": 16,
    "cost_function": COST,
}
CASES = [
    dict(BASE, seed=3, targets="random", maps="logits"),  # evaluation inputs: map logits, binary occupancy
    dict(BASE, seed=7, targets="zero", maps="labels", cost_function=dict(COST, SAFETY=0.1, LAMBDA=1.3)),
]
TERM_OPTION = {
    "SAFETY": "safety",
    "LAMBDA": "safety_lambda",
    "HEADWAY": "headway",
    "LRDIVIDER": "lane",
    "COMFORT": "comfort",
    "PROGRESS": "progress",
    "VOLUME": "learned",
}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("reference_planner")
    (tmp / "specs.json").write_text(json.dumps(CASES))
    paths = [p for p in os.environ.get("STP3_REFERENCE_DEPS", "").split(os.pathsep) if p] + [REPO]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(paths))
    driver = Path(__file__).parent / "reference" / "planner_driver.py"
    # run from the temporary folder: our package must not shadow the reference's (both are `stp3`)
    proc = subprocess.run(
        [sys.executable, str(driver), str(tmp / "specs.json"), str(tmp / "out.pt")],
        cwd=tmp,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return torch.load(tmp / "out.pt", weights_only=True)


def _cfg(case):
    xb, yb = case["x_bound"], case["y_bound"]
    over = [
        f"bev.x_bound={xb}",
        f"bev.y_bound={yb}",
        f"planning.horizon={case['n_future']}",
        f"planning.n_samples={case['sample_num']}",
        f"model.encoder.out_channels={case['channels']}",
        f"image.final_dim=[{8 * case['feature_hw'][0]},{8 * case['feature_hw'][1]}]",
        "model.encoder.downsample=8",
        f"planning.gru_hidden={case['gru_state']}",
    ]
    over += [f"planning.cell_cost.{TERM_OPTION[k]}={v}" for k, v in case["cost_function"].items()]
    return load_config("paper-reference", over)


def _ours(xy):
    """(..., 2+) reference axes (x right, y forward) -> ours (x forward, y left), yaw kept."""
    out = torch.stack([xy[..., 1], -xy[..., 0]], -1)
    return torch.cat([out, xy[..., 2:]], -1) if xy.shape[-1] > 2 else out


def _inputs(run):
    hd = run["hd_map"]
    if hd.shape[1] == 4:  # logits per layer: the probability of class 1, as the reference's softmax
        lane, drivable = torch.softmax(hd[:, 0:2], 1)[:, 1], torch.softmax(hd[:, 2:4], 1)[:, 1]
    else:
        lane, drivable = hd[:, 0].float(), hd[:, 1].float()
    B = hd.shape[0]
    return dict(
        occupancy=run["semantic"].float(),
        drivable=drivable,
        lane_divider=lane,
        cost_volume=run["cost_volume"],
        speed=run["v0"].float(),
        curvature=run["kappa"].float(),
        command=torch.tensor([["LEFT", "FORWARD", "RIGHT"].index(c) for c in run["commands"]]),
        front_feature=run["cam_front"],
        candidates=_ours(run["trajs"]),
        target_point=_ours(run["target"]) if run["target"].abs().sum() > 0 else None,
    ), B


def _planner(cfg, run):
    mapping = planning_reference_map(cfg)
    ref = {"planning." + k: v for k, v in run["state_dict"].items()}
    consts = planning_reference_constants(cfg)
    assert set(ref) == set(mapping) | set(consts), "the map covers every reference tensor, and only those"
    for k, v in consts.items():
        assert torch.equal(ref[k].float(), v), k
    planner = Planner(cfg)
    state = {mapping[k][len(OUR_PREFIX) :]: v for k, v in ref.items() if k in mapping}
    planner.load_state_dict(state, strict=True)
    return planner


def _close(ours, theirs, name, rel=1e-4):
    err = (ours.double() - theirs.double()).abs().max().item()
    scale = max(1.0, theirs.double().abs().max().item())
    assert err <= rel * scale, f"{name}: max abs difference {err:.3g} at scale {scale:.3g}"


@pytest.mark.parametrize("case", range(len(CASES)))
def test_sampler_matches_the_reference(reference, case):
    run = reference[case]
    T = run["spec"]["n_future"]
    for b, draws in enumerate(run["draws"]):
        acc, speed, pick, alpha, kind = (d.numpy() for d in draws)
        ours = reference_trajectory_set(
            float(run["v0"][b]), float(run["kappa"][b]), ReferenceDraws(acc, speed, pick, alpha, kind), T, 0.5
        )
        theirs = run["sets"][b][:, 1:].numpy()
        np.testing.assert_allclose(
            ours, np.stack([theirs[..., 1], -theirs[..., 0], theirs[..., 2]], -1), rtol=0, atol=1e-9
        )


@pytest.mark.parametrize("case", range(len(CASES)))
def test_costs_selection_and_refinement_match_the_reference(reference, case):
    run = reference[case]
    cfg = _cfg(run["spec"])
    planner = _planner(cfg, run).eval()
    inputs, B = _inputs(run)
    with torch.no_grad():
        out = planner(**inputs)
    for term, theirs in run["terms"].items():
        ours = out["cost_step_terms"][term] if theirs.ndim == 3 else out["cost_terms"][term]
        _close(ours, theirs, term)
        assert theirs.abs().sum() > 0 or term == "headway", (
            f"{term} is zero everywhere: the case tests nothing"
        )
    assert torch.equal(out["selected_index"], run["selected_index"])
    _close(out["refined_trajectory"][..., :2], _ours(run["final"][..., :2]), "refined trajectory")


@pytest.mark.parametrize("case", range(len(CASES)))
def test_training_loss_matches_the_reference(reference, case):
    run = reference[case]
    cfg = _cfg(run["spec"])
    planner = _planner(cfg, run).train()
    inputs, B = _inputs(run)
    gt = _ours(run["gt"])
    out = planner(**inputs, gt_trajectory=gt)
    _close(
        out["refined_trajectory"][..., :2], _ours(run["final_train"][..., :2]), "refined trajectory (train)"
    )
    loss = planning_loss(out, gt, None, cfg.planning.loss_weights, cfg.planning.loss_formulation)
    _close(loss["planning_margin"] + loss["planning_l1"], run["loss"], "planning loss")
