"""Session fixtures building the small synthetic worlds once per test session (owned by the synthetic-world code).

- ``synth_world``: 4 scenes x 16 samples at 400x225, seed 0, v1.0-mini (scene-0103 is the val scene), random
  routes with turns, stops and speed changes.
- ``synth_world_scenarios``: 3 scenes "straight", "left_turn", "right_turn", 12 samples each at 400x225, seed 1,
  one intermediate LIDAR_TOP sweep per keyframe interval.

Each yields a ``SynthWorld``: ``.dataroot`` (Path), ``.version``, ``.summary`` (the WorldSummary: truth per scene
and sample, map layers, re-rendering; see data_tools/synthetic/__init__.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from data_tools.synthetic import WorldSummary, generate_world


@dataclass
class SynthWorld:
    dataroot: Path
    version: str
    summary: WorldSummary

    @property
    def world(self) -> WorldSummary:
        return self.summary


@pytest.fixture(scope="session")
def synth_world(tmp_path_factory) -> SynthWorld:
    root = tmp_path_factory.mktemp("synth") / "world"
    summary = generate_world(
        root, version="v1.0-mini", n_scenes=4, samples_per_scene=16, image_size=(400, 225), seed=0
    )
    return SynthWorld(root, "v1.0-mini", summary)


@pytest.fixture(scope="session")
def synth_world_scenarios(tmp_path_factory) -> SynthWorld:
    root = tmp_path_factory.mktemp("synth_scenarios") / "world"
    summary = generate_world(
        root,
        version="v1.0-mini",
        n_scenes=3,
        samples_per_scene=12,
        image_size=(400, 225),
        seed=1,
        lidar_sweeps=1,
        scenarios=["straight", "left_turn", "right_turn"],
    )
    return SynthWorld(root, "v1.0-mini", summary)


def drivable_truth(city, X, Y):
    """Drivable cells by the city's own definition: within half_width of a road's centre line where the road is
    built, or inside an intersection's square."""
    xs, ys = city.road_coords
    hw = city.half_width
    out = np.zeros(X.shape, bool)
    for i, x in enumerate(xs):
        built = np.vectorize(lambda y, i=i: city.built_at(1, i, y))(Y)
        out |= (np.abs(X - x) <= hw) & built
    for j, y in enumerate(ys):
        built = np.vectorize(lambda x, j=j: city.built_at(0, j, x))(X)
        out |= (np.abs(Y - y) <= hw) & built
    for x in xs:
        for y in ys:
            out |= (np.abs(X - x) <= hw) & (np.abs(Y - y) <= hw)
    return out


def grid_tolerance(city, tol: float) -> float:
    """A world-frame distance tolerance ``tol`` (m) as a grid-frame one: scaled by the largest stretch of the inverse
    of the town's warp (the Jacobian's smallest singular value), sampled every 5 m over the canvas."""
    w = city.bend
    if w.identity:
        return tol
    g = np.stack(np.meshgrid(*(np.arange(0.0, w.size, 5.0),) * 2), -1).reshape(-1, 2)
    e = 1e-3
    jx = (w(g + [e, 0.0]) - w(g - [e, 0.0])) / (2 * e)
    jy = (w(g + [0.0, e]) - w(g - [0.0, e])) / (2 * e)
    J = np.stack([jx, jy], -1)  # (N, 2, 2): columns d world / d grid x, d grid y
    return tol / float(np.linalg.svd(J, compute_uv=False)[:, -1].min())
