"""Run the reference ST-P3 planner (OpenDriveLab/ST-P3) on random valid inputs and save everything for comparison.

Run in its own process, never beside our package (both are called ``stp3``):

    PYTHONPATH=/path/to/refdeps:/path/to/ST-P3 python tests/reference/planner_driver.py SPECS.json OUT.pt

SPECS.json: a list of cases, each {"seed", "batch", "x_bound", "y_bound", "n_future", "sample_num", "channels", "feature_hw",
"gru_state", "cost_function": {...}, "targets": "random" | "zero", "maps": "logits" | "labels"}.
OUT.pt (torch.save of a list, one dict of plain tensors, lists and dicts per case): the inputs in the reference's axes (x right, y forward),
the sampler's random draws as drawn, its trajectory sets, every cost term (each clamped as Cost_Function clamps
it) of the command groups, the selected index, the refined trajectory, the training loss and the planner's
state dict. Nothing here is the reference's code: it imports it and records what it computes.
"""

import json
import sys

import numpy as np
import torch


def main(spec_path: str, out_path: str) -> None:
    torch.save([run_case(spec) for spec in json.loads(open(spec_path).read())], out_path)


def run_case(spec: dict) -> dict:
    from stp3.models.planning_model import Planning
    from stp3.utils import sampler as ref_sampler

    from stp3.config import get_cfg

    cfg = get_cfg(
        cfg_dict={
            "LIFT": {"X_BOUND": spec["x_bound"], "Y_BOUND": spec["y_bound"]},
            "N_FUTURE_FRAMES": spec["n_future"],
            "PLANNING": {"SAMPLE_NUM": spec["sample_num"], "GRU_STATE_SIZE": spec["gru_state"]},
            "COST_FUNCTION": spec["cost_function"],
        }
    )
    B, T, M = spec["batch"], spec["n_future"], spec["sample_num"]
    X = int(round((spec["x_bound"][1] - spec["x_bound"][0]) / spec["x_bound"][2]))
    Y = int(round((spec["y_bound"][1] - spec["y_bound"][0]) / spec["y_bound"][2]))
    rng = np.random.default_rng(spec["seed"])
    torch.manual_seed(spec["seed"])
    np.random.seed(spec["seed"])

    # --- the sampler, with its random draws recorded in the order it makes them
    draws, real_rand, real_choice = [], np.random.rand, np.random.choice

    def rand(*shape):
        r = real_rand(*shape)
        draws[-1].append(np.array(r))
        return r

    def choice(*args, **kwargs):
        r = real_choice(*args, **kwargs)
        draws[-1].append(np.array(r))
        return r

    np.random.rand, np.random.choice = rand, choice
    v0 = rng.uniform(0.0, 12.0, B)
    kappa = rng.choice([-1.0, 1.0], B) * rng.uniform(0.0, 0.08, B)
    kappa[0] = 0.0  # the straight case and its clothoid heading rule
    sets = []
    t_interval = 0.5 / 10
    tt = np.arange(0, T * 0.5 + t_interval, t_interval)  # as the reference's dataset builds it
    for b in range(B):
        draws.append([])
        t0 = np.array([0.0, 1.0])
        n0 = np.array([1.0, 0.0]) if kappa[b] <= 0 else np.array([-1.0, 0.0])
        sets.append(ref_sampler.sample(float(v0[b]), float(kappa[b]), t0, n0, tt, M)[:, ::10])
    np.random.rand, np.random.choice = real_rand, real_choice
    trajs = torch.from_numpy(np.stack(sets)).float()  # (B, M, T + 1, 3), as the dataset gives it
    trajs_future = trajs[:, :, 1:]

    # --- random valid inputs
    g = torch.Generator().manual_seed(spec["seed"])
    cost_volume = torch.rand(B, T, X, Y, generator=g) * 3.0 - 1.0  # below 0, inside [0, 1] and above the cap
    occ = torch.rand(B, T, X, Y, generator=g) < 0.08
    occ[:, :, X // 2 + 6 : X // 2 + 14, Y // 2 - 3 : Y // 2 + 3] = True  # a vehicle ahead
    if spec["maps"] == "logits":
        lane = torch.randn(B, 2, X, Y, generator=g)
        lane[:, 1] -= 3.0
        lane[:, 1, :, Y // 2 + 4] += 8.0  # dividers along x, left and right of the ego
        lane[:, 1, :, Y // 2 - 5] += 8.0
        drivable = torch.randn(B, 2, X, Y, generator=g) * 2.0
        drivable[:, 1, :, Y // 2 - 8 : Y // 2 + 8] += 4.0
        hd_map = torch.cat([lane, drivable], 1)  # (B, 4, X, Y) logits: the reference's evaluation input
        semantic = occ
    else:
        lane = (torch.rand(B, 1, X, Y, generator=g) < 0.02).long()
        lane[:, 0, :, Y // 2 + 4] = 1
        drivable = (torch.rand(B, 1, X, Y, generator=g) < 0.7).long()
        hd_map = torch.cat([lane, drivable], 1)  # (B, 2, X, Y) labels: the reference's training input
        semantic = occ.long()
    if spec["targets"] == "random":
        target = torch.randn(B, 2, generator=g) * 6.0 + torch.tensor([0.0, 10.0])
    else:
        target = torch.zeros(B, 2)
    commands = [["LEFT", "FORWARD", "RIGHT"][i % 3] for i in range(B)]
    gt = torch.zeros(B, T + 1, 3)
    gt[:, 1:, 1] = torch.cumsum(torch.rand(B, T, generator=g) * 3.0 + 1.0, 1)
    gt[:, 1:, 0] = torch.cumsum(torch.randn(B, T, generator=g) * 0.3, 1)
    C = spec["channels"]
    H, W = spec["feature_hw"]
    cam_front = torch.randn(B, C, H, W, generator=g)

    # --- the planner with random weights and random batch-norm statistics
    model = Planning(cfg, C, 6, gru_state_size=spec["gru_state"])
    with torch.no_grad():
        for p in model.parameters():
            if p.requires_grad:
                p.copy_(torch.randn(p.shape, generator=g) * (0.5 if p.ndim > 1 else 0.1))
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.copy_(torch.randn(m.running_mean.shape, generator=g) * 0.1)
                m.running_var.copy_(torch.rand(m.running_var.shape, generator=g) + 0.5)
    state = {k: v.clone() for k, v in model.state_dict().items()}

    # every term as Cost_Function clamps it, from hooks on its sub-modules (first call = selection in eval)
    captured = {}
    names = {
        "safetycost": "safety",
        "headwaycost": "headway",
        "lrdividercost": "lane",
        "comfortcost": "comfort",
        "progresscost": "progress",
        "rulecost": "drivable",
        "costvolume": "learned",
    }

    def hook(term):
        def f(_module, _inputs, output):
            lo = -100.0 if term == "progress" else 0.0
            captured.setdefault(term, torch.clamp(output, lo, 100).detach().clone())

        return f

    handles = [
        getattr(model.cost_function, mod).register_forward_hook(hook(term)) for mod, term in names.items()
    ]
    picked = {}
    select = model.select

    def recording_select(*args, **kwargs):
        out = select(*args, **kwargs)
        picked["trajectory"] = out.detach().clone()
        picked["candidates"] = args[0].detach().clone()
        return out

    model.select = recording_select
    model.eval()
    with torch.no_grad():
        _, final = model(cam_front, trajs_future, gt[:, 1:], cost_volume, semantic, hd_map, commands, target)
    for h in handles:
        h.remove()
    K = M // 3
    index = []
    for b in range(B):  # the selected trajectory's index in its command group (copies repeat the group 3x)
        hit = (picked["candidates"][b] == picked["trajectory"][b]).all(-1).all(-1).nonzero()
        index.append(int(hit[0]) % K)
    model.select = select
    model.train()
    loss, final_train = model(
        cam_front, trajs_future, gt[:, 1:], cost_volume, semantic, hd_map, commands, target
    )

    return {
        "spec": spec,
        "v0": torch.from_numpy(v0),
        "kappa": torch.from_numpy(kappa),
        "draws": [[torch.from_numpy(np.asarray(d)) for d in per] for per in draws],
        "sets": torch.from_numpy(np.stack(sets)),
        "trajs": trajs_future,
        "cost_volume": cost_volume,
        "semantic": semantic,
        "hd_map": hd_map,
        "target": target,
        "commands": commands,
        "gt": gt[:, 1:],
        "cam_front": cam_front,
        "state_dict": state,
        "terms": {k: v[:, :K] for k, v in captured.items()},  # (B, 3K, ...) holds the group three times
        "selected_index": torch.tensor(index),
        "final": final.detach(),
        "loss": loss.detach(),
        "final_train": final_train.detach(),
    }


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
