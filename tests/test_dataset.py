"""SequenceDataset over a hand-made cache: frames, labels in the present frame, flow, trajectory, command,
visibility switch, images, depth, collate / DataLoader, bad inputs. (Against the synthetic world: see
test_preprocess_world.py.)"""

import math

import numpy as np
import pytest
import torch

from stp3.config import config_to_dict, load_config
from stp3.data import cache
from stp3.data.dataset import SequenceDataset, collate, make_dataloader
from stp3.data.depth_bins import depth_bins_spec, sample_depth_bins
from stp3.data.images import encode_jpeg, normalize_images
from stp3.errors import UserError
from stp3.geometry import LEFT, egomotion, flat_pose_matrix, yaw_quaternion

N_SAMPLES = 10
EGO_STEP = 2.5  # m per keyframe (5 m/s), heading +y in the world
CAR_STEP = 2.0  # m per keyframe (4 m/s), same heading, 4 m to the ego's left


def ego_pose_world(k, turn_radius=None):
    if turn_radius is None:
        return flat_pose_matrix(yaw_quaternion(math.pi / 2), [100.0, 200.0 + EGO_STEP * k, 0.0])
    a = EGO_STEP * k / turn_radius  # on a left circle of the given radius, starting heading +x
    return flat_pose_matrix(
        yaw_quaternion(a), [turn_radius * math.sin(a), turn_radius * (1 - math.cos(a)), 0.0]
    )


def make_scene(
    cfg, path, name="scene-0001", turn_radius=None, jpeg=True, extra_box=True, split="train", depth_bins=True
):
    n, N = N_SAMPLES, len(cfg.image.cameras)
    X, Y = cfg.bev_size
    poses = np.stack([ego_pose_world(k, turn_radius) for k in range(n)])
    rows = {k: [] for k in ("sample_index", "instance_id", "category", "visibility", "center", "size", "yaw")}
    for k in range(n):
        car_world = np.array([96.0, 201.25 + CAR_STEP * k, 0.0, 1.0])
        c = np.linalg.inv(poses[k]) @ car_world
        rows["sample_index"].append(k)
        rows["instance_id"].append(1)
        rows["category"].append(cache.VEHICLE)
        rows["visibility"].append(4)
        rows["center"].append(c[:3])
        rows["size"].append([2.0, 4.0, 1.5])
        rows["yaw"].append(math.pi / 2 - math.atan2(poses[k][1, 0], poses[k][0, 0]))
        if extra_box and k >= 5:  # a level-1 car that only ever appears late: filtered unless switched off
            rows["sample_index"].append(k)
            rows["instance_id"].append(2)
            rows["category"].append(cache.VEHICLE)
            rows["visibility"].append(1)
            rows["center"].append([-10.0, -10.0, 0.0])
            rows["size"].append([2.0, 4.0, 1.5])
            rows["yaw"].append(0.0)
    K = np.array([[316.0, 0, 200.0], [0, 316.0, 112.5], [0, 0, 1]])
    uvd = np.array([[200.0, 112.5, 11.0], [10.0, 200.0, 40.0]], np.float32)  # camera 0 of every sample
    index = np.zeros((n, N, 2), np.int64)
    index[:, 0] = np.stack([np.arange(n) * 2, np.full(n, 2)], 1)
    fe = np.tile(np.eye(4), (n, 1, 1))
    for k in range(n - 1):
        fe[k] = egomotion(poses[k], poses[k + 1])
    arrays = {
        "sample_token": [f"tok{k}" for k in range(n)],
        "timestamp": np.arange(n, dtype=np.int64) * 500000,
        "valid": np.ones(n, bool),
        "ego_pose": poses,
        "future_egomotion": fe,
        "speed": np.full(n, 5.0, np.float32),
        "curvature": np.zeros(n, np.float32),
        "camera/intrinsics": np.tile(K, (n, N, 1, 1)).astype(np.float32),
        "camera/extrinsics": np.tile(np.eye(4), (n, N, 1, 1)).astype(np.float32),
        "camera/size": np.tile([225, 400], (n, N, 1)).astype(np.int32),
        "camera/path": [[f"samples/{c}/{k}.jpg" for c in cfg.image.cameras] for k in range(n)],
        "labels/segmentation": np.zeros((n, X, Y), np.uint8),
        "labels/pedestrian": np.zeros((n, X, Y), np.uint8),
        "labels/instance": np.zeros((n, X, Y), np.int32),
        "hdmap": np.zeros((n, len(cfg.data.hdmap_layers), X, Y), np.uint8),
        "boxes/sample_index": np.array(rows["sample_index"], np.int32),
        "boxes/instance_id": np.array(rows["instance_id"], np.int32),
        "boxes/category": np.array(rows["category"], np.uint8),
        "boxes/visibility": np.array(rows["visibility"], np.uint8),
        "boxes/center": np.array(rows["center"], np.float32),
        "boxes/size": np.array(rows["size"], np.float32),
        "boxes/yaw": np.array(rows["yaw"], np.float32),
        "instance_token": ["inst-a", "inst-b"],
        "depth/index": index,
        "depth/uvd": np.tile(uvd, (n, 1)),
    }
    arrays["hdmap"][:, 0, 5, 7] = 1
    # stored depth bins as preprocessing computes them (checked against hand-computed bins below)
    arrays["depth/bins"] = np.stack(
        [
            sample_depth_bins(
                [arrays["depth/uvd"][s : s + c] for s, c in index[k]], arrays["camera/size"][k], cfg
            )
            for k in range(n)
        ]
    )
    h, w = cfg.image.final_dim
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = 200
    img[..., 1] = 50
    jp = [[encode_jpeg(img, 100)] * N for _ in range(n)] if jpeg else None
    attrs = {
        "scene_name": name,
        "scene_token": name,
        "split": split,
        "location": "boston-seaport",
        "config": config_to_dict(cfg),
        "config_hash": "x",
        "devkit_version": "1.2.0",
        "speed_source": "can_bus",
        "hdmap_layers": list(cfg.data.hdmap_layers),
        "cameras": list(cfg.image.cameras),
        "images_cached": jpeg,
        "image_final_dim": list(cfg.image.final_dim),
        "image_resize_scale": float(cfg.image.resize_scale),
        "image_top_crop": int(cfg.image.top_crop),
        "sweeps": 1,
        "depth_source": "lidar",
        "skipped": [],
        # depth_bins=False: bins made for another d_bound, so the dataset must bin the sparse points itself
        "depth_bins": depth_bins_spec(cfg)
        if depth_bins
        else dict(depth_bins_spec(cfg), d_bound=[1.0, 9.0, 4.0]),
    }
    cache.write_scene(cache.scene_file(path, name), cache.SceneData(arrays, attrs, jp))


@pytest.fixture
def tiny():
    return load_config("tiny")


@pytest.fixture
def hand_cache(tmp_path, tiny):
    make_scene(tiny, tmp_path)
    cache.write_manifest(tmp_path)
    return tmp_path


def expected_cells(x_centre, half, lo=-32.0, res=1.0):
    """Indices whose cell centre lo + (i + 0.5) res lies in [x_centre - half, x_centre + half]."""
    a = math.ceil((x_centre - half - lo) / res - 0.5)
    b = math.floor((x_centre + half - lo) / res - 0.5)
    return list(range(a, b + 1))


def test_windows_and_shapes(hand_cache, tiny):
    ds = SequenceDataset(hand_cache, tiny, "train", planning=False)
    R, F = 3, 4
    assert len(ds) == N_SAMPLES - (R - 1) - F  # windows need all S frames inside the scene
    b = ds[0]
    X, Y = tiny.bev_size
    He, We = tiny.feature_size
    assert b["image"].shape == (R, 6, 3, 64, 128) and b["image"].dtype == torch.uint8
    assert b["segmentation"].shape == (R + F, X, Y) and b["segmentation"].dtype == torch.int64
    assert b["centerness"].shape == (R + F, 1, X, Y) and b["offset"].shape == (R + F, 2, X, Y)
    assert b["hdmap"].shape == (2, X, Y) and b["hdmap"][0, 5, 7] == 1 and b["hdmap"].sum() == 1
    assert b["depth"].shape == (R, 6, He, We)
    assert b["gt_trajectory"].shape == (6, 3) and b["gt_trajectory_mask"].all()
    assert b["intrinsics"].shape == (R, 6, 3, 3) and b["extrinsics"].shape == (R, 6, 4, 4)
    assert len(SequenceDataset(hand_cache, tiny, "train", planning=True)) == N_SAMPLES - 2 - 6


@pytest.mark.parametrize("present", [2, 3])
def test_labels_in_present_frame_and_flow(hand_cache, tiny, present):
    ds = SequenceDataset(hand_cache, tiny, "train", planning=True)
    b = ds[present - 2]
    assert b["sample_token"] == f"tok{present}"
    for t in range(ds.S):
        k = present - 2 + t  # scene index of window frame t
        # car centre in the present frame: x = (201.25 + 2k) - (200 + 2.5 p), y = 100 - 96
        x = 1.25 + CAR_STEP * k - EGO_STEP * present
        rows, cols = expected_cells(x, 2.0), expected_cells(4.0, 1.0)
        expect = np.zeros(tiny.bev_size, np.int64)
        expect[np.ix_(rows, cols)] = 1
        np.testing.assert_array_equal(b["instance"][t].numpy(), expect, err_msg=f"frame {t}")
        np.testing.assert_array_equal(b["segmentation"][t].numpy(), expect)
        # centerness peaks at the centre cells, flow = the motion of the centroid (2 cells in x per frame)
        cen = b["centerness"][t, 0].numpy()
        ci = (rows[0] + rows[-1]) / 2
        assert cen.max() == pytest.approx(np.exp(-((math.floor(ci) - ci) ** 2 + 0.25) / 9.0), abs=1e-5)
        if t + 1 < ds.S:
            fl = b["flow"][t].numpy()[:, expect == 1]
            np.testing.assert_allclose(fl[0], CAR_STEP, atol=1e-6)
            np.testing.assert_allclose(fl[1], 0.0, atol=1e-6)
        assert (b["offset"][t].numpy()[:, expect == 0] == 255).all()
    assert (b["flow"][ds.S - 1] == 255).all()


def test_visibility_switch(hand_cache, tiny):
    # window 1: present = sample 3, frames 1..9; the level-1 car shows up in the future frames only
    b = SequenceDataset(hand_cache, tiny, "train", planning=True)[1]
    assert b["instance"].max() == 1  # the late level-1 car is filtered
    tiny.data.filter_invisible_vehicles = False
    b = SequenceDataset(hand_cache, tiny, "train", planning=True)[1]
    assert b["instance"].max() == 2
    # ids in the window follow first appearance: car 1 first, the late car second
    # own-frame centre (-10, -10) of sample 9 is (5, -10) in the present frame: 4 x 2 cells
    assert (b["instance"][-1] == 2).sum() == 8


def test_trajectory_egomotion_and_command_straight(hand_cache, tiny):
    ds = SequenceDataset(hand_cache, tiny, "train", planning=True)
    b = ds[0]
    traj = b["gt_trajectory"].numpy()
    np.testing.assert_allclose(traj[:, 0], EGO_STEP * np.arange(1, 7), atol=1e-4)
    np.testing.assert_allclose(traj[:, 1:], 0.0, atol=1e-4)
    assert int(b["command"]) == 1
    fe = b["future_egomotion"].numpy()
    # frame t -> t+1 of a straight drive: points move back by the step
    np.testing.assert_allclose(fe[0, :3, 3], [-EGO_STEP, 0, 0], atol=1e-4)
    assert b["speed"] == pytest.approx(5.0)


def test_left_turn_command(tmp_path, tiny):
    make_scene(tiny, tmp_path, turn_radius=10.0)
    cache.write_manifest(tmp_path)
    b = SequenceDataset(tmp_path, tiny, "train", planning=True)[0]
    traj = b["gt_trajectory"].numpy()
    a = EGO_STEP * 6 / 10.0  # heading change after 6 steps on the circle
    np.testing.assert_allclose(traj[-1], [10 * math.sin(a), 10 * (1 - math.cos(a)), a], atol=1e-4)
    assert int(b["command"]) == LEFT


@pytest.mark.parametrize("stored_bins", [True, False])
def test_images_intrinsics_depth(tmp_path, tiny, stored_bins):
    make_scene(tiny, tmp_path, depth_bins=stored_bins)
    cache.write_manifest(tmp_path)
    ds = SequenceDataset(tmp_path, tiny, "train")
    assert ds.depth_from_cache == stored_bins
    b = ds[0]
    img = b["image"][0, 0]  # (3, H, W) uint8 RGB planes
    assert img.dtype == torch.uint8
    np.testing.assert_allclose(img.double().mean((1, 2)).numpy(), [200, 50, 0], atol=3)
    # 400x225 -> scale 0.32 -> 128x72, 8 rows cropped from the top
    np.testing.assert_allclose(
        b["intrinsics"][0, 0].numpy(), [[101.12, 0, 64.0], [0, 101.12, 36.0 - 8], [0, 0, 1]], atol=1e-3
    )
    d = b["depth"][0, 0].numpy()  # (8, 16)
    assert b["depth"].dtype == torch.int64
    # (200, 112.5) -> (64, 28) final -> feature cell (3, 8); 11 m -> bin floor((11 - 2) / 2) = 4
    # (10, 200) -> (3.2, 56) -> cell (7, 0); 40 m beyond d_max 34 -> ignored
    expect = np.full((8, 16), 255)
    expect[3, 8] = 4
    np.testing.assert_array_equal(d, expect)
    assert (b["depth"][0, 1:] == 255).all()


def test_normalize_images_hand_values_and_refuses_float():
    img = torch.zeros(1, 2, 3, 2, 2, dtype=torch.uint8)  # (B, N, 3, H, W)
    img[..., 0, :, :] = 255
    img[..., 1, :, :] = 51
    mean, std = [0.5, 0.2, 0.1], [0.25, 0.5, 2.0]
    out = normalize_images(img, mean, std)
    assert out.dtype == torch.float32 and out.shape == img.shape and out.device == img.device
    # (255/255 - 0.5) / 0.25 = 2; (51/255 - 0.2) / 0.5 = 0; (0 - 0.1) / 2 = -0.05
    np.testing.assert_allclose(out[0, 0, :, 0, 0].numpy(), [2.0, 0.0, -0.05], atol=1e-6)
    assert torch.all(out[..., 1, :, :].abs() < 1e-6)
    with pytest.raises(UserError, match="uint8"):
        normalize_images(out, mean, std)  # already normalized: refuse to do it twice
    with pytest.raises(UserError, match="3, H, W"):
        normalize_images(torch.zeros(2, 4, 4, dtype=torch.uint8), mean, std)


def test_depth_bins_config_must_fit_uint8(tiny):
    bad = load_config("tiny", ["depth.ignore_index=3"])  # collides with bin 3
    with pytest.raises(UserError, match="ignore_index"):
        sample_depth_bins([np.zeros((0, 3), np.float32)], np.array([[225, 400]]), bad)


def test_collate_and_dataloader(hand_cache, tiny):
    ds = SequenceDataset(hand_cache, tiny, "train")
    batch = collate([ds[0], ds[1]])
    assert batch["image"].shape[0] == 2 and batch["sample_token"] == ["tok2", "tok3"]
    dl = make_dataloader(ds, tiny, shuffle=False, batch_size=3)
    b = next(iter(dl))
    assert b["segmentation"].shape[:2] == (3, 7) and b["scene"] == ["scene-0001"] * 3


def test_bad_inputs(hand_cache, tmp_path_factory, tiny):
    with pytest.raises(UserError, match="unknown split 'nope'"):
        SequenceDataset(hand_cache, tiny, "nope")
    with pytest.raises(UserError, match="manifest"):
        SequenceDataset(tmp_path_factory.mktemp("empty"), tiny)
    other = load_config("tiny", ["bev.x_bound=[-16.0,16.0,1.0]"])
    with pytest.raises(UserError, match="BEV grid"):
        SequenceDataset(hand_cache, other)
    other = load_config("tiny", ["image.final_dim=[32,64]"])
    with pytest.raises(UserError, match="dataroot"):
        SequenceDataset(hand_cache, other)


def test_check_reports_truncated_file(hand_cache):
    from data_tools.preprocess import check

    assert all(r.ok for r in check(hand_cache))
    p = cache.scene_file(hand_cache, "scene-0001")
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    res = check(hand_cache)
    assert len(res) == 1 and not res[0].ok and res[0].problems


def test_check_reports_bad_depth_bins_and_jpeg_index(hand_cache, tiny):
    import h5py

    from data_tools.preprocess import check

    p = cache.scene_file(hand_cache, "scene-0001")
    with h5py.File(p, "r+") as f:
        f["depth/bins"][0, 0, 0, 0] = 16  # tiny: 16 bins (0..15), ignore 255 -> 16 is neither
        idx = f["camera/jpeg_index"][()]
        idx[3, 2, 1] += 10**6  # beyond the byte array
        f["camera/jpeg_index"][...] = idx
    (res,) = check(hand_cache)
    assert not res.ok
    assert any("depth/bins: values outside [0, 16)" in x for x in res.problems)
    assert any("camera/jpeg_index" in x for x in res.problems)
