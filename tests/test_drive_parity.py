"""Replay parity: the expert drives two routes in the closed loop while a network plans; the same routes written
by the synthetic writer, preprocessed and read by the dataset give the same batches (per key within its
tolerance) and the same plans; and the checkpoint's recorded image path decides the loop's image path."""

import pytest
import torch


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    from stp3.builders import build_model
    from stp3.checkpoint import save_checkpoint
    from stp3.config import config_to_dict, load_config

    cfg = load_config("tiny", ["planning.n_samples=30"])
    torch.manual_seed(0)
    model = build_model(cfg, "planning")
    path = tmp_path_factory.mktemp("parity") / "planning.pt"
    save_checkpoint(
        path,
        {
            "model": model.state_dict(),
            "config": config_to_dict(cfg),
            "stage": "planning",
            "step": 0,
            "data_source": {"images": "cache", "jpeg_quality": 95},
        },
    )
    return path


def test_replay_parity_on_two_routes(checkpoint, tmp_path):
    from data_tools.closed_loop.agents import make_agent
    from data_tools.closed_loop.parity import TOLERANCES, replay_parity
    from data_tools.closed_loop.world_adapter import make_route, open_world

    agent = make_agent("model", checkpoint)
    assert agent.image_path == {"images": "cache", "jpeg_quality": 95}  # from the checkpoint, not the config
    assert agent.cfg.data.cache_images is False
    world = open_world("synthetic:0", (400, 225))
    routes = [make_route(world, i, 0, 6.0, 6, 0.5, 2.0) for i in range(2)]
    res = replay_parity(world, routes, agent, tmp_path)
    # 6 s routes: the loop plans at keyframes 4..16, the dataset has full planning windows at 2..10
    assert res.per_route == {"route-000": 7, "route-001": 7}
    for key, (tol, _) in TOLERANCES.items():
        assert res.worst[key] <= tol, (key, res.worst[key], res.table())


def test_plans_are_sensitive_to_the_inputs_parity_compares(checkpoint):
    """The plan tolerance means something: moving the speed by 1 m/s moves this network's plan by more."""
    from data_tools.closed_loop.agents import make_agent
    from data_tools.closed_loop.parity import TOLERANCES

    agent = make_agent("model", checkpoint)
    cfg = agent.cfg
    R, N = cfg.time.receptive_field, len(cfg.image.cameras)
    H, W = cfg.image.final_dim
    g = torch.Generator().manual_seed(0)
    batch = {
        "image": torch.randint(0, 255, (1, R, N, 3, H, W), dtype=torch.uint8, generator=g),
        "intrinsics": torch.tensor([[100.0, 0, 64], [0, 100.0, 32], [0, 0, 1]]).expand(1, R, N, 3, 3).clone(),
        "extrinsics": torch.eye(4).expand(1, R, N, 4, 4).clone(),
        "future_egomotion": torch.eye(4).expand(1, R + cfg.future_frames(True), 4, 4).clone(),
        "speed": torch.tensor([5.0]),
        "curvature": torch.tensor([0.0]),
        "command": torch.tensor([1]),
    }
    a = agent._run(batch)
    batch["speed"] = torch.tensor([6.0])
    b = agent._run(batch)
    assert abs(a[:, :2] - b[:, :2]).max() > TOLERANCES["plan"][0]
