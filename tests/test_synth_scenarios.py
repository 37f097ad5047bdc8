"""Event scenarios of the synthetic world: constant velocity collides around the event, the GT ego never does.

Checked on the written dataset with the official devkit: ego poses and annotated boxes as any user reads them,
box overlap with shapely (independent of the world's own collision code), the event time from the scene
description's machine-readable label."""

from __future__ import annotations

import numpy as np
import pytest
from nuscenes.nuscenes import NuScenes
from pyquaternion import Quaternion
from shapely.geometry import Polygon

from data_tools.synthetic import generate_world
from data_tools.synthetic.presets import PRESETS, preset_kwargs
from stp3.errors import UserError
from stp3.metrics.breakdown import parse_description

EVENTS = (
    "lead_brake",
    "ped_crossing",
    "cut_in",
    "intersection_yield",
    "intersection_left",
    "intersection_right",
)
EGO_L, EGO_W, EGO_AHEAD = 4.084, 1.85, 1.44  # docs/design.md's ego footprint
HORIZON = 6  # 3 s at 0.5 s


def rect(cx, cy, yaw, length, width) -> Polygon:
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.array(
        [
            [length / 2, width / 2],
            [-length / 2, width / 2],
            [-length / 2, -width / 2],
            [length / 2, -width / 2],
        ]
    )
    return Polygon(local @ np.array([[c, -s], [s, c]]).T + [cx, cy])


@pytest.fixture(scope="module")
def events_world(tmp_path_factory):
    root = tmp_path_factory.mktemp("events") / "world"
    scen = list(EVENTS) + ["cut_in", "ped_crossing"]
    generate_world(
        root,
        version="v1.0-mini",
        n_scenes=8,
        samples_per_scene=20,
        image_size=(160, 90),
        seed=5,
        scenarios=scen,
        lidar_azimuths=256,
    )
    return NuScenes("v1.0-mini", str(root), verbose=False)


def scene_tracks(nusc, scene):
    """Keyframe ego poses (K, 3) x, y, yaw and per keyframe the annotated footprints (shapely)."""
    ego, boxes = [], []
    tok = scene["first_sample_token"]
    while tok:
        s = nusc.get("sample", tok)
        ep = nusc.get("ego_pose", nusc.get("sample_data", s["data"]["LIDAR_TOP"])["ego_pose_token"])
        R = Quaternion(ep["rotation"]).rotation_matrix
        ego.append([ep["translation"][0], ep["translation"][1], np.arctan2(R[1, 0], R[0, 0])])
        frame = []
        for a in s["anns"]:
            ann = nusc.get("sample_annotation", a)
            w, length = ann["size"][0], ann["size"][1]
            frame.append(
                rect(
                    ann["translation"][0],
                    ann["translation"][1],
                    Quaternion(ann["rotation"]).yaw_pitch_roll[0],
                    length,
                    w,
                )
            )
        boxes.append(frame)
        tok = s["next"]
    return np.array(ego), boxes


def test_constant_velocity_collides_and_the_gt_does_not(events_world):
    nusc = events_world
    share = {}
    for scene in nusc.scene:
        fields = parse_description(scene["description"])
        name, t_ev = fields["scenario"], float(fields["event_t"])
        ego, boxes = scene_tracks(nusc, scene)
        K = len(ego)
        # the GT ego never overlaps an annotated object at any keyframe
        for k in range(K):
            fp = rect(
                ego[k, 0] + EGO_AHEAD * np.cos(ego[k, 2]),
                ego[k, 1] + EGO_AHEAD * np.sin(ego[k, 2]),
                ego[k, 2],
                EGO_L,
                EGO_W,
            )
            assert not any(fp.intersects(b) for b in boxes[k]), (name, k)
        # constant velocity from each present around the event: straight on at the last 0.5 s's speed
        hits = []
        for k in range(1, K - HORIZON):
            if not (t_ev - 1.0 <= 0.5 * k <= t_ev + 2.0):
                continue
            v = np.hypot(*(ego[k, :2] - ego[k - 1, :2])) / 0.5
            f = np.array([np.cos(ego[k, 2]), np.sin(ego[k, 2])])
            hit = False
            for j in range(1, HORIZON + 1):
                c = ego[k, :2] + (v * 0.5 * j + EGO_AHEAD) * f
                fp = rect(c[0], c[1], ego[k, 2], EGO_L, EGO_W)
                hit |= any(fp.intersects(b) for b in boxes[k + j])
            hits.append(hit)
        assert len(hits) >= 5, name
        share.setdefault(name, []).extend(hits)
        # the ego reacts plausibly: it slows down around the event, never brakes harder than 8 m/s^2
        speed = np.hypot(*np.diff(ego[:, :2], axis=0).T) / 0.5
        assert np.abs(np.diff(speed)).max() / 0.5 < 8.0, name
        before = speed[max(0, int(t_ev / 0.5) - 2)]
        assert speed[int(t_ev / 0.5) :].min() < 0.7 * before, name
    print(
        "\nconstant-velocity collision share around the event:",
        {k: f"{np.mean(v):.0%} of {len(v)}" for k, v in share.items()},
    )
    assert set(share) == set(EVENTS)
    for name, hits in share.items():
        assert np.mean(hits) > 0.5, (name, hits)


def test_presets():
    kw = preset_kwargs("benchmark")
    assert kw["version"] == "v1.0-trainval" and kw["n_scenes"] == 50 and kw["samples_per_scene"] == 40
    assert set(kw["scenarios"]) == set(EVENTS) | {"random"} and len(kw["scenarios"]) == 50
    # val windows: a fifth of the scenes, each with samples - (R - 1) - max(F, T) windows (R = 3, T = 6)
    from data_tools.synthetic import scene_names

    names = scene_names(kw["version"], kw["n_scenes"])
    val = [k for k, (_, split) in enumerate(names) if split == "val"]
    assert len(val) >= 10 and len(val) * (kw["samples_per_scene"] - 2 - 6) >= 300
    assert set(EVENTS) <= {kw["scenarios"][k] for k in val}  # every event scenario is in val
    demo = preset_kwargs("demo")
    demo_val = [
        k for k, (_, split) in enumerate(scene_names(demo["version"], demo["n_scenes"])) if split == "val"
    ]
    assert len(demo_val) == 5 and len(demo_val) * (demo["samples_per_scene"] - 2 - 6) == 40
    assert all(demo["scenarios"][k] not in ("random", "straight") for k in demo_val)
    assert PRESETS["demo"]["samples_per_scene"] >= 16
    with pytest.raises(UserError, match="unknown synth preset"):
        preset_kwargs("nope")


def test_event_scenes_need_long_enough_scenes(tmp_path):
    with pytest.raises(UserError, match="at least 16 samples"):
        generate_world(tmp_path / "w", n_scenes=1, samples_per_scene=8, scenarios=["cut_in"])


def test_cli_preset_options_override(tmp_path, capsys):
    """`stp3 synth --preset demo` takes the preset's scenario mix; an explicit --samples-per-scene overrides its
    length, and too short scenes for event scenarios get one clear line."""
    from stp3cli.main import main

    with pytest.raises(SystemExit) as e:
        main(["synth", "--out", str(tmp_path / "w"), "--preset", "demo", "--samples-per-scene", "8"])
    assert e.value.code != 0
    err = capsys.readouterr().err
    assert "event scenarios need scenes of at least 16 samples" in err and "Traceback" not in err
    assert not (tmp_path / "w").exists()
