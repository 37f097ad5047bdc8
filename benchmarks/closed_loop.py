"""Closed-loop benchmark: agents driven on the routes of several world seeds, with bootstrap intervals; and replay
parity (does the loop feed a network what training fed it?).

    .venv/bin/python benchmarks/closed_loop.py --out DIR [--worlds 0:eastleigh,1:fairhaven] [--routes 16]
        [--seconds 20]
        [--agent NAME=KIND[:CHECKPOINT] ...] [--workers 2]
    .venv/bin/python benchmarks/closed_loop.py --replay-parity --checkpoint CKPT [--routes 2] [--seconds 6]
        [--world synthetic:0] --out DIR

Driving: every agent (default: expert, constant-velocity; add constant motion, the network and the ego-MLP with
``--agent cm=constant-motion --agent stp3=model:runs/planning/checkpoints/last.pt --agent
ego-mlp=ego-mlp:runs/ego-mlp/checkpoints/last.pt``) drives
``--routes`` routes of each world with ``stp3 drive``'s runner (one resumable run folder per agent and world under
``--out``: a rerun continues). A world is ``SEED`` (the town that seed draws) or ``SEED:TOWN`` (a named town,
data_tools/synthetic/towns.py; the default is the two held-out towns); world j of the list drives the routes of
route seed ``--route-seed`` + j. A checkpoint trained on one of the worlds' towns is refused (its ``data_source``
lists the towns of its training scenes): the table is for towns training never saw. The routes of all worlds are
pooled: DS, RC and IP are means over routes with a
percentile bootstrap 95 % interval over routes; collisions, red lights etc. per driven km; outside route lanes
as the mean percentage; completed routes. Prints a markdown table, writes ``table.md``, ``summary.json`` and
``driving_score.png`` (DS per agent with its interval) into ``--out`` (atomically). benchmarks/driving.py drives
its trained checkpoints through :func:`drive_table`.

Replay parity (``--replay-parity``): the expert drives ``--routes`` routes while the network of ``--checkpoint``
plans; the same routes are written as a dataroot, preprocessed and read by the dataset; prints the largest
difference per batch key against its tolerance and the largest difference of the two plans; exit status 1 when
a difference exceeds its tolerance.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def parse_agent(spec: str) -> tuple[str, str, str | None]:
    """'NAME=KIND[:CHECKPOINT]' or 'KIND' -> (name, kind, checkpoint)."""
    name, _, rest = spec.partition("=") if "=" in spec else (spec, "", spec)
    kind, _, ckpt = rest.partition(":")
    return name, kind, ckpt or None


def parse_worlds(text: str) -> list[dict]:
    """'0:eastleigh,1' -> [{"spec": "synthetic:0:eastleigh", "seed": 0, "town": "eastleigh"}, {"spec":
    "synthetic:1", "seed": 1, "town": "seed-1"}]; UserError on a bad entry."""
    from data_tools.synthetic.towns import check_town, seed_town
    from stp3.errors import UserError

    out = []
    for item in (x.strip() for x in text.split(",") if x.strip()):
        seed_s, _, town = item.partition(":")
        try:
            seed = int(seed_s)
        except ValueError:
            raise UserError(f"--worlds: {item!r} is not SEED or SEED:TOWN") from None
        town = check_town(town) if town else None
        spec = f"synthetic:{seed}:{town}" if town else f"synthetic:{seed}"
        out.append({"spec": spec, "seed": seed, "town": town or seed_town(seed)})
    if not out:
        raise UserError("--worlds: no world given")
    return out


def check_unseen(agents: list, worlds: list) -> None:
    """UserError when an agent's checkpoint was trained on scenes of one of the worlds' towns."""
    from data_tools.synthetic.towns import check_held_out
    from stp3.checkpoint import load_checkpoint

    for name, _, ckpt in agents:
        if not ckpt:
            continue
        towns = (load_checkpoint(ckpt, check_config=False).get("data_source") or {}).get("towns")
        if towns is None:
            print(
                f"warning: {name}: {ckpt} records no training towns; cannot check that the worlds are unseen"
            )
            continue
        check_held_out(towns, [w["town"] for w in worlds])


def drive_table(args) -> dict:
    """Drive every agent of ``args.agent`` on ``args.routes`` routes of each world of ``args.worlds`` (the
    command line's namespace; ``args.image_size``, (W, H) of the cameras, optional: default 400x225) into
    ``args.out``/<agent>/world-<seed>-<town>, pool the routes per agent and write table.md, summary.json and
    driving_score.png. Returns the summary."""
    from data_tools.closed_loop.runner import DriveOptions, run_drive
    from stp3.files import atomic_write
    from stp3.metrics.closed_loop import aggregate

    out = Path(args.out)
    agents = [parse_agent(a) for a in (args.agent or ["expert", "constant-velocity"])]
    worlds = parse_worlds(args.worlds)
    check_unseen(agents, worlds)
    summary = {
        "command": " ".join(sys.argv),
        "worlds": [w["spec"] for w in worlds],
        "towns": [w["town"] for w in worlds],
        "route_seeds": [args.route_seed + j for j in range(len(worlds))],
        "routes_per_world": args.routes,
        "agents": {},
    }
    for name, kind, ckpt in agents:
        routes = []
        t0 = time.perf_counter()
        for j, w in enumerate(worlds):
            res = run_drive(
                DriveOptions(
                    world=w["spec"],
                    out=str(out / name / f"world-{w['seed']}-{w['town']}"),
                    routes=args.routes,
                    agent=kind,
                    checkpoint=ckpt,
                    seed=args.route_seed + j,
                    workers=args.workers,
                    seconds=args.seconds,
                    image_size=getattr(args, "image_size", None),
                    progress=False,
                )
            )
            routes += [dict(r, world_seed=w["seed"], town=w["town"]) for r in res["results"]["routes"]]
        agg = aggregate(routes)
        summary["agents"][name] = {"kind": kind, "checkpoint": ckpt, "aggregate": agg}
        print(f"{name}: {len(routes)} routes in {time.perf_counter() - t0:.0f} s", flush=True)
    table = format_summary(summary)
    print(table)
    with atomic_write(out / "table.md") as tmp:
        tmp.write_text(table + "\n")
    with atomic_write(out / "summary.json") as tmp:
        tmp.write_text(json.dumps(summary, indent=1, sort_keys=True, allow_nan=False) + "\n")
    plot(summary, out / "driving_score.png")
    return summary


def format_summary(summary: dict) -> str:
    """Markdown table of the pooled aggregates: one row per agent."""
    head = (
        "| agent | routes | DS [95 % CI] | RC [95 % CI] | IP [95 % CI] | collisions / km ped / veh / static "
        "| outside % | route deviations | blocked | completed |"
    )
    lines = [head, "|" + "---|" * 10]
    for name, a in summary["agents"].items():
        g = a["aggregate"]
        km = g["infractions_per_km"]
        tot = g["infractions"]

        def ci(key, fmt, g=g):
            lo, hi = g[f"{key}_ci95"]
            return f"{fmt.format(g[key])} [{fmt.format(lo)}, {fmt.format(hi)}]"

        lines.append(
            f"| {name} | {g['routes']} | {ci('driving_score', '{:.1f}')} | {ci('route_completion', '{:.1f}')} "
            f"| {ci('infraction_penalty', '{:.3f}')} | {km['collision_pedestrian']:.1f} / "
            f"{km['collision_vehicle']:.1f} / {km['collision_static']:.1f} | {tot['outside_route_lanes']:.1f} "
            f"| {tot['route_deviation']} | {tot['agent_blocked']} | {g['completed']}/{g['routes']} |"
        )
    return "\n".join(lines)


def plot(summary: dict, path: Path) -> None:
    """driving_score.png: a bar per agent of the summary, its mean DS with the bootstrap 95 % interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(summary["agents"])
    ds = [summary["agents"][n]["aggregate"]["driving_score"] for n in names]
    ci = [summary["agents"][n]["aggregate"]["driving_score_ci95"] for n in names]
    err = [[d - c[0] for d, c in zip(ds, ci)], [c[1] - d for d, c in zip(ds, ci)]]
    fig, ax = plt.subplots(figsize=(1.4 * len(names) + 2, 3.2))
    ax.bar(range(len(names)), ds, yerr=err, capsize=6, color="#4c72b0")
    ax.set_xticks(range(len(names)), names)
    ax.set_ylabel("driving score")
    ax.set_ylim(0, 105)
    n = summary["agents"][names[0]]["aggregate"]["routes"] if names else 0
    ax.set_title(f"{n} routes of towns {', '.join(summary['towns'])}, bootstrap 95 % intervals", fontsize=9)
    fig.tight_layout()
    from stp3.files import atomic_write

    with atomic_write(path, keep_suffix=True) as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)


def parity(args) -> int:
    from data_tools.closed_loop.agents import make_agent
    from data_tools.closed_loop.parity import replay_parity
    from data_tools.closed_loop.world_adapter import config_route, open_world

    agent = make_agent("model", args.checkpoint)
    world = open_world(args.world)
    routes = [config_route(world, i, args.route_seed, args.seconds, agent.cfg) for i in range(args.routes)]
    work = Path(args.out)
    shutil.rmtree(work / "dataroot", ignore_errors=True)
    shutil.rmtree(work / "cache", ignore_errors=True)
    t0 = time.perf_counter()
    res = replay_parity(world, routes, agent, work)
    print(
        f"replay parity: {args.world}, {args.routes} routes of {args.seconds:g} s, {args.checkpoint} "
        f"(images: {agent.image_path}), {time.perf_counter() - t0:.0f} s"
    )
    print(res.table())
    (work / "parity.json").write_text(
        json.dumps(
            {
                "worst": res.worst,
                "steps": res.steps,
                "per_route": res.per_route,
                "ok": res.ok,
                "records": res.records,
            },
            indent=1,
        )
        + "\n"
    )
    return 0 if res.ok else 1


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--replay-parity", action="store_true")
    ap.add_argument("--checkpoint", help="planning checkpoint (replay parity)")
    ap.add_argument("--world", default="synthetic:0", help="world of the replay parity routes")
    ap.add_argument(
        "--worlds",
        default="0:eastleigh,1:fairhaven",
        help="worlds of the driving table: SEED or SEED:TOWN, comma-separated (default: the held-out towns)",
    )
    ap.add_argument("--routes", type=int, default=None, help="routes per world (16; replay parity: 2)")
    ap.add_argument("--seconds", type=float, default=None, help="expert seconds per route (20; parity: 6)")
    ap.add_argument("--route-seed", type=int, default=0)
    ap.add_argument("--agent", action="append", help="NAME=KIND[:CHECKPOINT] (repeatable)")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    Path(args.out).mkdir(parents=True, exist_ok=True)
    if args.replay_parity:
        if not args.checkpoint:
            ap.error("--replay-parity needs --checkpoint (a planning checkpoint)")
        args.routes = args.routes or 2
        args.seconds = args.seconds or 6.0
        return parity(args)
    args.routes = args.routes or 16
    args.seconds = args.seconds or 20.0
    from stp3.errors import UserError

    try:
        drive_table(args)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
