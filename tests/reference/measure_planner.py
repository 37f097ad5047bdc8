"""Before / after figures of the planner defaults on the synthetic world (docs/reference.md).

    PYTHONPATH=. python tests/reference/measure_planner.py WORKDIR [--steps N] [--skip-training]

1. Costs alone: on every planning window of a synthetic world (tiny config), the planner scores its sampled set
   with the ground-truth occupancy and map (zero cost volume) and we score its *selected* trajectory against the
   expert (L2, collisions; stp3 protocol), for the cost formulations ``area`` (the old default), ``cells`` (the
   new default) and ``cells`` with the reference's look-up bugs.
2. Training: the planning stage trained from scratch for N steps with the old planning defaults, with the old
   ones plus the new loss weights, with the new defaults and with the new ones plus ``train_costs_from=gt``; the
   refined trajectory on the val split (same steps, same seed).
Writes WORKDIR/planner_measure.json and prints a Markdown table.
"""

import argparse
import json
from pathlib import Path

import torch

OLD = ["planning.cost_style=area", "planning.train_costs_from=predicted", "planning.loss_weights=[1.0,1.0]"]
REFERENCE_LOOKUPS = [
    "planning.cell_cost.box_offset=0.5",
    "planning.cell_cost.lambda_cells_as_metres=true",
    "planning.cell_cost.reference_box_lookup=true",
    "planning.cell_cost.reference_point_lookup=true",
]


def build_world(work: Path):
    from data_tools.preprocess import PreprocessOptions, run_preprocess
    from data_tools.synthetic import generate_world
    from stp3.config import load_config

    world, cache = work / "world", work / "cache"
    if not (world / "v1.0-mini").exists():
        generate_world(world, version="v1.0-mini", n_scenes=6, samples_per_scene=20, seed=5)
    if not (cache / "manifest.json").exists():
        run_preprocess(
            load_config("tiny"),
            PreprocessOptions(
                dataroot=str(world),
                version="v1.0-mini",
                out=str(cache),
                splits=("train", "val"),
                cache_images=True,
                progress=False,
            ),
        )
    return cache


def costs_only(cache: Path, overrides: list[str]) -> dict:
    from stp3.config import load_config
    from stp3.data.dataset import SequenceDataset, collate
    from stp3.metrics.planning import PlanningMetrics
    from stp3.models.planning import Planner
    from stp3.models.planning.inputs import ground_truth_cost_maps

    cfg = load_config("tiny", overrides)
    planner = Planner(cfg).eval()
    metric = PlanningMetrics.from_config(cfg, "stp3")
    R, T = cfg.time.receptive_field, cfg.planning.horizon
    n, expert_cheapest = 0, 0
    for split in ("train", "val"):
        ds = SequenceDataset(cache, cfg, split, planning=True)
        loader = torch.utils.data.DataLoader(ds, batch_size=8, collate_fn=collate)
        for batch in loader:
            maps = ground_truth_cost_maps(batch, cfg)
            B = maps["occupancy"].shape[0]
            X, Y = cfg.bev_size
            H, W = cfg.feature_size
            with torch.no_grad():
                out = planner(
                    maps["occupancy"],
                    maps["drivable"],
                    maps["lane_divider"],
                    torch.zeros(B, T, X, Y),
                    batch["speed"],
                    batch["curvature"],
                    batch["command"],
                    torch.zeros(B, 16, H, W),
                    gt_trajectory=batch["gt_trajectory"],
                    gt_mask=batch["gt_trajectory_mask"],
                )
            metric.update_from_batch(out["selected_trajectory"], batch, R - 1)
            expert_cheapest += int((out["expert_cost"] <= out["costs"].min(-1).values).sum())
            n += B
    res = metric.compute()
    return {
        "windows": n,
        "l2_3s": res["l2_3s"],
        "l2_1s": res["l2_1s"],
        "collision_footprint_3s": res["collision_footprint_3s"],
        "collision_box_3s": res["collision_box_3s"],
        "expert_cheapest_pct": 100.0 * expert_cheapest / max(n, 1),
    }


def trained(cache: Path, work: Path, name: str, overrides: list[str], steps: int) -> dict:
    from stp3.config import load_config
    from stp3.evaluation import evaluate
    from stp3.training import train

    cfg = load_config("tiny", overrides + ["optim.seed=0"])
    out = work / "runs" / name
    result = train(cache, cfg, "planning", out, max_steps=steps, progress=False)
    ckpt = getattr(result, "checkpoint", None) or (out / "checkpoints" / "last.pt")
    report = evaluate(ckpt, cache, "val", protocol="stp3")
    m = report.planning["stp3"]["stp3"]
    return {k: m[k] for k in ("l2_1s", "l2_3s", "collision_footprint_3s", "collision_box_3s")}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("work", type=Path)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--skip-training", action="store_true")
    ap.add_argument("--skip-costs", action="store_true")
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)  # two threads on a shared 2-core machine spin far slower than one
    cache = build_world(args.work)
    res = {}
    if not args.skip_costs:
        res["costs_only"] = {
            "area (old default)": costs_only(cache, ["planning.cost_style=area"]),
            "cells (new default)": costs_only(cache, []),
            "cells + reference look-ups": costs_only(cache, REFERENCE_LOOKUPS),
        }
    if not args.skip_training:
        res["training"] = {
            "old defaults": trained(cache, args.work, "old", OLD, args.steps),
            "old + loss_weights [1, 10]": trained(
                cache, args.work, "old_w110", OLD[:2] + ["planning.loss_weights=[1.0,10.0]"], args.steps
            ),
            "new defaults": trained(cache, args.work, "new", [], args.steps),
            "new + train_costs_from=gt": trained(
                cache, args.work, "new_gt", ["planning.train_costs_from=gt"], args.steps
            ),
        }
    name = (
        "planner_measure.json" if not (args.skip_costs or args.skip_training) else "planner_measure_part.json"
    )
    (args.work / name).write_text(json.dumps(res, indent=1))
    for part, rows in res.items():
        keys = list(next(iter(rows.values())))
        print(f"\n{part}\n| variant | " + " | ".join(keys) + " |\n|---|" + "---|" * len(keys))
        for k, v in rows.items():
            print(
                f"| {k} | "
                + " | ".join(f"{x:.3f}" if isinstance(x, float) else str(x) for x in v.values())
                + " |"
            )


if __name__ == "__main__":
    main()
