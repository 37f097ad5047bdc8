"""The closed-loop learning benchmark (benchmarks/driving.py) and its constant-motion agent."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------------------------------ constant motion
def test_constant_motion_plan_is_the_arc_of_the_present_speed_and_yaw_rate():
    """5 m/s on curvature 0.1 1/m (yaw rate 0.5 rad/s), keyframes 0.5 s apart: after k keyframes the heading is
    0.25 k rad and the rear axle at (sin(0.25 k) / 0.1, (1 - cos(0.25 k)) / 0.1), values computed by hand."""
    from data_tools.closed_loop.agents import Observation, make_agent

    agent = make_agent("constant-motion")
    assert agent.horizon == 6 and agent.dt == 0.5
    plan = agent.plan(Observation(0.0, np.eye(4), 5.0, 0.1, 1))
    want = np.array(
        [
            [2.474039593, 0.310875783, 0.25],
            [4.794255386, 1.224174381, 0.50],
            [6.816387600, 2.683111311, 0.75],
            [8.414709848, 4.596976941, 1.00],
            [9.489846194, 6.846776492, 1.25],
            [9.974949866, 9.292627983, 1.50],
        ]
    )
    assert plan.shape == (6, 5)
    np.testing.assert_allclose(plan[:, :3], want, atol=2e-5)
    np.testing.assert_allclose(plan[:, 3:], [[5.0, 0.1]] * 6)
    # right turn: the mirror image; straight: constant velocity's plan; standing (or reversing): no motion
    right = agent.plan(Observation(0.0, np.eye(4), 5.0, -0.1, 1))
    np.testing.assert_allclose(right[:, :3], want * [1, -1, -1], atol=2e-5)
    straight = agent.plan(Observation(0.0, np.eye(4), 4.0, 0.0, 1))
    np.testing.assert_allclose(straight[:, :3], [[2.0 * k, 0.0, 0.0] for k in range(1, 7)], atol=1e-6)
    still = agent.plan(Observation(0.0, np.eye(4), -1.0, 0.2, 1))
    np.testing.assert_allclose(still[:, :4], 0.0, atol=1e-9)


def test_constant_motion_matches_the_open_loop_baseline():
    """The open-loop baseline (stp3.metrics.planning.baseline_trajectories) of a window whose last past interval
    is the arc of speed v and curvature k is the agent's plan for that speed and curvature."""
    import torch

    from data_tools.closed_loop.agents import Observation, arc_motion, make_agent
    from stp3.metrics.planning import baseline_trajectories

    v, k = 7.0, -0.04
    E = torch.from_numpy(np.linalg.inv(arc_motion(v, k, 0.5)))  # frame R-2 into frame R-1
    batch = {"future_egomotion": torch.stack([E, E, E])[None].float()}
    open_loop = baseline_trajectories(batch, 3, 6, 0.5)["constant_motion"][0].numpy()
    plan = make_agent("constant-motion").plan(Observation(0.0, np.eye(4), v, k, 1))
    np.testing.assert_allclose(plan[:, :3], open_loop, atol=1e-4)


def test_drive_with_constant_motion(tmp_path):
    """stp3 drive --agent constant-motion runs and scores its routes."""
    from stp3cli.main import main

    out = tmp_path / "cm"
    with pytest.raises(SystemExit) as e:
        main(["drive", "--world", "synthetic:0", "--agent", "constant-motion", "--routes", "1", "--seconds", "2",
              "--out", str(out)])  # fmt: skip
    assert e.value.code == 0
    res = json.loads((out / "results.json").read_text())
    assert res["settings"]["agent"] == "constant-motion" and res["routes"][0]["agent"] == "constant-motion"
    assert res["routes"][0]["distance_m"] > 1.0
